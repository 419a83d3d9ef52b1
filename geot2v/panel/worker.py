"""Child-process entry point of the local executor: one pack of clips; the job (rows, their folders
and the whole :class:`~geot2v.runspec.RunSpec`) comes pickled on stdin from the parent panel
process."""

import ctypes
import json
import logging
import os
import pickle
import signal
import sys

from geot2v.panel.run import profile_rows


def die_with_parent(parent: int) -> None:
    """Ask the kernel to kill this process when its parent dies (Linux ``PR_SET_PDEATHSIG``), and
    exit at once if the parent is already gone: a worker never outlives the panel that started
    it."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    # not Linux: the parent's own stop handling still ends its workers
    except (
        OSError,
        AttributeError,
    ):
        pass
    if os.getppid() != parent:
        os._exit(1)


def main() -> int:
    """Profile the job's clips; print their results as one JSON line (the parent reads the last
    line)."""
    die_with_parent(int(os.environ.get("GEOT2V_PANEL_PARENT", os.getppid())))
    # progress and warnings go to stderr, which the local executor keeps as RUN/logs/worker-*.log
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # written by geot2v.panel.run._run_local, never by a user
    job = pickle.loads(sys.stdin.buffer.read())
    res = profile_rows(job["rows"], job["spec"], job["clip_dirs"])
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
