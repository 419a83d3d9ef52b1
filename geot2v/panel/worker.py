"""Child-process entry point of the local executor: one pack of clips; the job (rows, their folders and
the whole :class:`~geot2v.runspec.RunSpec`) comes pickled on stdin from the parent panel process."""

import json
import logging
import pickle
import sys

from geot2v.panel.run import profile_rows


def main() -> int:
    """Profile the job's clips; print their results as one JSON line (the parent reads the last line)."""
    # progress and warnings go to stderr, which the local executor keeps as RUN/logs/worker-*.log
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    job = pickle.loads(sys.stdin.buffer.read())  # written by geot2v.panel.run._run_local, never by a user
    res = profile_rows(job["rows"], job["spec"], job["clip_dirs"])
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
