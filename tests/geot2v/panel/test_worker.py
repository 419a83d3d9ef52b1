"""The local executor's launcher: preloaded once, a fresh forked worker per call, each reporting
its exit like a subprocess."""

import os
import signal
import subprocess
import time

import pytest

from geot2v.panel.worker import Launcher

STATE = {"touched": False}


def _report(tag: str) -> dict:
    """What a worker sees: its environment, its parent, the module state it started from."""
    seen = dict(STATE)
    STATE["touched"] = True  # a later worker must not see this
    print(f"hello from {tag}")
    return {"tag": tag, "env": os.environ.get("GEOT2V_TEST_WORKER"), "ppid": os.getppid()} | seen


def _exit(code: int) -> None:
    os._exit(code)


def _raise() -> None:
    raise ValueError("broken clip")


def _sleep() -> None:
    time.sleep(120)


@pytest.fixture
def launcher(tmp_path):
    env = dict(os.environ, GEOT2V_PANEL_PARENT=str(os.getpid()))
    # a preloaded module that prints to stdout at import must not garble the protocol
    la = Launcher(env, tmp_path / "launcher.log", ("json", "this"))
    yield la
    la.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for this purpose
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(")")[-1].split()[0] != "Z"


def test_each_worker_runs_its_call_from_the_launchers_state(launcher, tmp_path):
    runs = []
    for k in range(2):
        log = tmp_path / f"w{k}.log"
        w = launcher.start(_report, (f"w{k}",), log, {"GEOT2V_TEST_WORKER": str(k)})
        assert w.wait(timeout=60) == 0
        runs.append((w.results(), log.read_text(), w.result_path))
    for k, (res, text, path) in enumerate(runs):
        assert res == {
            "tag": f"w{k}",
            "env": str(k),
            "ppid": launcher.pid,
            "touched": False,  # the first worker's change stayed in that worker
        }
        assert f"hello from w{k}" in text and not path.exists()
    # what the preloaded `this` printed went to the launcher's log, not into the protocol
    assert "Beautiful is better than ugly" in (tmp_path / "launcher.log").read_text()


def test_a_failed_worker_reports_its_exit_and_leaves_a_traceback(launcher, tmp_path):
    w = launcher.start(_exit, (3,), tmp_path / "a.log", {})
    assert w.wait(timeout=60) == 3 and w.results() is None
    w = launcher.start(_raise, (), tmp_path / "b.log", {})
    assert w.wait(timeout=60) == 1 and w.results() is None
    assert "ValueError: broken clip" in (tmp_path / "b.log").read_text()


def test_a_worker_is_stopped_like_a_process_and_none_outlives_the_launcher(launcher, tmp_path):
    w = launcher.start(_sleep, (), tmp_path / "a.log", {})
    assert w.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        w.wait(timeout=0.2)
    w.terminate()
    assert w.wait(timeout=30) == -signal.SIGTERM
    w = launcher.start(_sleep, (), tmp_path / "b.log", {})
    pid = w.pid
    assert _alive(pid)
    launcher.close()
    t0 = time.time()
    while _alive(pid) and time.time() - t0 < 10:
        time.sleep(0.1)
    assert not _alive(pid)
    assert w.poll() is not None  # a worker of a closed launcher reads as ended


def test_a_launcher_that_dies_takes_its_workers_and_is_started_again(launcher, tmp_path):
    w = launcher.start(_sleep, (), tmp_path / "a.log", {})
    first = launcher.pid
    os.kill(first, signal.SIGKILL)
    assert w.wait(timeout=30) == -signal.SIGKILL and w.lost
    t0 = time.time()
    while _alive(w.pid) and time.time() - t0 < 10:
        time.sleep(0.1)
    assert not _alive(w.pid)  # the kernel ended the worker with its launcher
    w = launcher.start(_report, ("again",), tmp_path / "b.log", {})
    assert launcher.pid != first and w.wait(timeout=60) == 0 and not w.lost
    assert w.results()["tag"] == "again"
