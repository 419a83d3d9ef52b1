"""The local executor's workers: a fresh process per pack of clips, forked from a preloaded one.

Importing the profiling stack (torch and its compiler front end, which the first optimizer pulls
in, pycolmap, PyAV, OpenCV, SciPy) cost every clip's process about 2.5 s on one idle core, an eighth
of a ``smoke`` profile (``benchmarks/bench_panel_cpu.py``). A run therefore starts one *launcher*
process (``python -m geot2v.panel.worker MODULE...``, its environment the workers' own: thread
counts, the panel's pid) that imports the modules named once and then forks one worker per pack on
request. Each worker starts from the launcher's state, never from another clip's, so a clip's result
does not depend on which clips ran before it (the tests compare resumed runs to whole ones); a
worker that crashes or is killed takes only its own pack with it. This module imports nothing of the
profiling stack itself: what a worker runs comes with its request.

Protocol (pipes, one parent per launcher): the parent writes frames (4-byte big-endian length,
then a pickle of ``{"call": bytes, "log": path, "result": path, "env": {...}}``, where ``call``
pickles a function and its arguments) to the launcher's stdin; the launcher answers ``started PID``
for each, and ``exit PID RC`` when a worker ends (RC as :attr:`subprocess.Popen.returncode`:
negative for a signal). The worker appends its stderr and stdout to ``log`` and writes what the
call returns (JSON) to ``result`` by an atomic rename. At the end of its stdin the launcher kills
the workers still running and exits; a launcher or worker whose parent dies is killed by the
kernel.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import traceback
from pathlib import Path

from geot2v.io.atomic import write_json


def die_with_parent(parent: int) -> None:
    """Ask the kernel to kill this process when its parent dies (Linux ``PR_SET_PDEATHSIG``), and
    exit at once if the parent is already gone: a worker never outlives the panel that started
    it."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    # not Linux: the parent's own stop handling still ends its workers
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        os._exit(1)


def _frame(data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + data


def _read_exact(fd: int, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def _returncode(status: int) -> int:
    return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)


# --------------------------------------------------------------------------- the launcher process
def _work(req: dict, launcher: int) -> None:
    """A forked worker: run the request's call, write what it returns (JSON), exit (never
    returns)."""
    code = 1
    try:
        # stdin from /dev/null, stdout and stderr to the log: the launcher's pipes stay its own
        for path, flags, fds in (
            (os.devnull, os.O_RDONLY, (0,)),
            (req["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, (1, 2)),
        ):
            fd = os.open(path, flags, 0o644)
            for target in fds:
                os.dup2(fd, target)
            os.close(fd)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        die_with_parent(launcher)
        os.environ.update(req["env"])  # before anything reads it (CUDA_VISIBLE_DEVICES)
        # progress and warnings go to the log, which the executor keeps as RUN/logs/worker-*.log
        logging.basicConfig(
            level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s"
        )
        fn, args = pickle.loads(req["call"])  # written by the executor, never by a user
        write_json(req["result"], fn(*args))
        code = 0
    except BaseException:
        traceback.print_exc()
    finally:
        for s in (sys.stdout, sys.stderr):
            try:
                s.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)


def serve(preload: list[str]) -> int:
    """The launcher: import ``preload``, then fork a worker for every request on stdin until its
    end."""
    die_with_parent(int(os.environ.get("GEOT2V_PANEL_PARENT", os.getppid())))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the panel stops its workers itself
    # the protocol keeps the pipe to itself: what else writes to stdout (a library at import, say)
    # goes to the log with stderr
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    for mod in preload:
        try:
            __import__(mod)
        except ImportError as e:  # only a head start: the worker that needs it fails with it
            print(f"launcher: {mod} not preloaded: {e}", file=sys.stderr, flush=True)
    inp, me = sys.stdin.fileno(), os.getpid()
    children: set[int] = set()

    def reap(block: bool = False) -> None:
        while children:
            pid, status = os.waitpid(-1, 0 if block else os.WNOHANG)
            if pid == 0:
                return
            children.discard(pid)
            out.write(f"exit {pid} {_returncode(status)}\n")
            out.flush()

    while True:
        ready = select.select([inp], [], [], 0.05)[0]
        reap()
        if not ready:
            continue
        head = _read_exact(inp, 4)
        body = None if head is None else _read_exact(inp, struct.unpack(">I", head)[0])
        if body is None:
            break
        req = pickle.loads(body)
        pid = os.fork()
        if pid == 0:
            out.close()
            _work(req, me)
        children.add(pid)
        out.write(f"started {pid}\n")
        out.flush()
    for pid in children:  # the parent is gone or done: no worker outlives it
        os.kill(pid, signal.SIGKILL)
    reap(block=True)
    return 0


# ----------------------------------------------------------------------------- the parent's side
class _Server:
    """One launcher process and what it has reported: the workers it started and their exits."""

    def __init__(self, env: dict, log, preload: tuple[str, ...]):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "geot2v.panel.worker", *preload],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=log,
            env=env,
        )
        self.cond = threading.Condition()
        self.started: list[int] = []
        self.exits: dict[int, int] = {}
        self.dead = False
        threading.Thread(target=self._listen, daemon=True).start()

    def _listen(self) -> None:
        for line in self.proc.stdout:
            word, *nums = line.decode(errors="replace").split()
            with self.cond:
                if word == "started" and len(nums) == 1:
                    self.started.append(int(nums[0]))
                elif word == "exit" and len(nums) == 2:
                    self.exits[int(nums[0])] = int(nums[1])
                self.cond.notify_all()
        with self.cond:
            self.dead = True
            self.cond.notify_all()

    def fork(self, req: dict) -> int | None:
        """The pid of a worker forked for ``req``, or None when the launcher is gone."""
        try:
            self.proc.stdin.write(_frame(pickle.dumps(req)))
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            return None
        with self.cond:
            self.cond.wait_for(lambda: self.started or self.dead)
            return self.started.pop(0) if self.started else None

    def returncode(self, pid: int | None) -> int | None:
        with self.cond:
            if pid in self.exits:
                return self.exits[pid]
            return -signal.SIGKILL if self.dead or pid is None else None

    def lost(self, pid: int | None) -> bool:
        with self.cond:
            return pid not in self.exits and (pid is None or self.dead)

    def close(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class Launcher:
    """The parent's handle on a run's launcher: :meth:`start` forks a worker and returns a
    :class:`Worker`, which polls, waits and stops like a :class:`subprocess.Popen`. A launcher
    that died (its workers die with it) is started again for the next worker."""

    def __init__(self, env: dict, log_path: Path, preload: tuple[str, ...] = ()):
        self.env, self.log_path, self.preload = env, Path(log_path), tuple(preload)
        self._log = open(log_path, "ab")
        self._server = _Server(env, self._log, self.preload)

    @property
    def pid(self) -> int:
        """The launcher process's pid (the parent of every worker it forks)."""
        return self._server.proc.pid

    def start(self, fn, args: tuple, log_path: Path, env: dict) -> Worker:
        """Fork a worker that runs ``fn(*args)`` (both pickled) with ``env`` added to its
        environment, its output appended to ``log_path``."""
        if self._server.dead:
            self._server.close()
            self._server = _Server(self.env, self._log, self.preload)
        result = Path(log_path).with_suffix(".json")
        req = {
            "call": pickle.dumps((fn, args)),
            "log": str(log_path),
            "result": str(result),
            "env": env,
        }
        return Worker(self._server, self._server.fork(req), result, self.log_path)

    def close(self) -> None:
        """End the launcher (it kills a worker still running) and wait for it."""
        self._server.close()
        self._log.close()


class Worker:
    """One forked worker (``pid`` None: the launcher was gone before it could fork)."""

    def __init__(self, server: _Server, pid: int | None, result: Path, launcher_log: Path):
        self._server, self.pid, self.result_path = server, pid, result
        self.launcher_log = launcher_log

    def poll(self) -> int | None:
        """The exit code (negative: the signal that ended it), or None while it runs."""
        return self._server.returncode(self.pid)

    @property
    def lost(self) -> bool:
        """Ended with its launcher, which never reported its exit (see the launcher's log)."""
        return self._server.lost(self.pid)

    def wait(self, timeout: float | None = None) -> int:
        """Its exit code once it ends; :class:`subprocess.TimeoutExpired` after ``timeout``."""
        with self._server.cond:
            self._server.cond.wait_for(lambda: self.poll() is not None, timeout)
        rc = self.poll()
        if rc is None:
            raise subprocess.TimeoutExpired(f"worker {self.pid}", timeout)
        return rc

    def _signal(self, sig: int) -> None:
        if self.pid is not None and self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        """SIGTERM, if it still runs."""
        self._signal(signal.SIGTERM)

    def kill(self) -> None:
        """SIGKILL, if it still runs."""
        self._signal(signal.SIGKILL)

    def results(self) -> list | None:
        """What the worker's call returned (and its file removed), or None."""
        try:
            res = json.loads(self.result_path.read_text())
        except (OSError, ValueError):
            return None
        self.result_path.unlink(missing_ok=True)
        return res


if __name__ == "__main__":
    sys.exit(serve(sys.argv[1:]))
