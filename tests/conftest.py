import os
from pathlib import Path

import numpy as np
import pytest

from geot2v.cli import main as geot2v_main
from geot2v.panel.run import THREAD_VARS
from tests.helpers import FIX

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("GEOT2V_SHARED", ROOT.parent / "shared"))
DATA = SHARED / "data"


@pytest.fixture(scope="session")
def shared_data():
    if not DATA.exists():
        pytest.skip(f"shared real data not present at {DATA}")
    return DATA


@pytest.fixture(scope="session")
def small_orbit():
    """A 64x64, 49-frame procedural orbit with ground truth (rendered once per test run)."""
    from controlbench.scenes import PathSpec, RenderSpec, render_clip

    return render_clip(
        "object_centric", 0, PathSpec("orbit", "fast", 49, seed=0), RenderSpec(64, 2)
    )


@pytest.fixture(scope="session")
def small_lateral():
    from controlbench.scenes import PathSpec, RenderSpec, render_clip

    return render_clip("indoor_room", 1, PathSpec("lateral", "slow", 9, seed=1), RenderSpec(64, 2))


# the run-wide and module-wide fixtures that cost a validation, a profile or a fit: their tests
# share one pytest-xdist worker, so that each is computed once (see pytest_collection_modifyitems)
SHARED_COSTLY = ("validated", "estimated", "tiny_profile", "eager_pack")


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one test worker per core this process may run on (its CPU affinity)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def pytest_configure(config):
    """Test workers side by side run their numerical libraries on one thread each: two workers of
    two threads on two cores oversubscribe them, and OpenMP's spin-waits make that several times
    slower. The variables are set before the workers start (they and the panel workers they spawn
    inherit them); a serial run keeps the libraries' defaults."""
    if getattr(config.option, "numprocesses", None) or os.environ.get("PYTEST_XDIST_WORKER"):
        for var in THREAD_VARS:
            os.environ.setdefault(var, "1")


def pytest_collection_modifyitems(config, items):
    """Under ``--dist loadgroup`` the tests of one costly shared fixture form one group (one worker
    computes it), and the groups go first: their long chains start while the rest spread over the
    other workers."""

    def rank(item):
        return next(
            (i for i, f in enumerate(SHARED_COSTLY) if f in item.fixturenames), len(SHARED_COSTLY)
        )

    for item in items:
        if rank(item) < len(SHARED_COSTLY):
            item.add_marker(pytest.mark.xdist_group(SHARED_COSTLY[rank(item)]))
    items.sort(key=rank)


def rng(seed=0):
    return np.random.default_rng(seed)


def backward_warp(img_next, flow):
    """Frame t reconstructed from frame t+1 and the forward flow t -> t+1 (bilinear)."""
    import cv2

    h, w = flow.shape[:2]
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(
        np.asarray(img_next, np.float32), jj + flow[..., 0], ii + flow[..., 1], cv2.INTER_LINEAR
    )


@pytest.fixture(scope="session")
def tiny_profile(tmp_path_factory):
    """The committed 49-frame fixture profiled once with the smoke preset (oracle cameras); tests
    copy it before they change anything."""
    out = tmp_path_factory.mktemp("tiny") / "p"
    assert (
        geot2v_main(
            [
                "profile",
                str(FIX / "frames"),
                "--preset",
                "smoke",
                "--gt",
                str(FIX / "gt.npz"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    return out


@pytest.fixture(scope="session")
def validated(tmp_path_factory):
    from controlbench.expectations import run_validation
    from controlbench.suite import build_suite, load_spec

    root = tmp_path_factory.mktemp("smoke")
    real = DATA / "real_static"
    build_suite(
        load_spec("smoke"),
        root / "suite",
        real_root=str(real) if real.exists() else None,
        progress=False,
    )
    rc = run_validation(root / "suite", "smoke", out=root / "validate", workers=2)
    return root, rc
