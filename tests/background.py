"""The ControlBench validations the metric-semantics tests read, run in a child process while the tests
that do not need them run (``tests/conftest.py`` starts them after collection and moves the tests that
read them to the end of the run).

Each is exactly what ``controlbench build SPEC`` then ``controlbench validate SUITE --preset PRESET
--workers 2`` does; the two of a run go one after the other in one child, so that the child's two
workers and the tests in the main process share the cores instead of queueing for them.

Run as ``python -m tests.background ROOT NAME SPEC PRESET REAL_ROOT [NAME SPEC PRESET REAL_ROOT ...]``:
each validation goes to ``ROOT/NAME/{suite,validate}`` and its exit status to ``ROOT/NAME/rc``.
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Validation:
    """One suite to build and validate: the fixture's name, the suite spec, the preset, the real sources."""

    name: str
    spec: str
    preset: str
    real_root: str = ""


class BackgroundValidations:
    """The validations of one test run, in one child process started at once."""

    def __init__(self, root: Path, jobs: list[Validation]):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.names = [j.name for j in jobs]
        args = [x for j in jobs for x in (j.name, j.spec, j.preset, j.real_root)]
        self.log = self.root / "background.log"
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "tests.background", str(self.root), *args], cwd=ROOT,
                                         stdout=log, stderr=subprocess.STDOUT)

    def result(self, name: str, timeout: float = 3600) -> tuple[Path, int]:
        """``(ROOT/NAME, exit status of its validation)`` once it is done; raises with the child's log when
        the child died before it."""
        rc_file = self.root / name / "rc"
        t0 = time.time()
        while not rc_file.exists():
            if self.proc.poll() is not None and not rc_file.exists():
                raise RuntimeError(f"the background validation {name} did not finish (child exit "
                                   f"{self.proc.returncode}):\n{self.log.read_text()[-4000:]}")
            if time.time() - t0 > timeout:
                raise TimeoutError(f"the background validation {name} took over {timeout:.0f} s")
            time.sleep(0.5)
        return self.root / name, int(rc_file.read_text())

    def close(self) -> None:
        """Stop the child if it is still running (an interrupted test run)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(30)


def main(argv: list[str]) -> int:
    from controlbench.expectations import run_validation
    from controlbench.suite import build_suite, load_spec

    root, rest = Path(argv[0]), argv[1:]
    for i in range(0, len(rest), 4):
        name, spec, preset, real = rest[i:i + 4]
        d = root / name
        build_suite(load_spec(spec), d / "suite", real_root=real or None, progress=False)
        rc = run_validation(d / "suite", preset, out=d / "validate", workers=2)
        (d / "rc.tmp").write_text(str(rc))
        (d / "rc.tmp").replace(d / "rc")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
