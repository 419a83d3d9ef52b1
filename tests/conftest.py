
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from geot2v.cli import main as geot2v_main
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

    return render_clip("object_centric", 0, PathSpec("orbit", "fast", 49, seed=0), RenderSpec(64, 2))


@pytest.fixture(scope="session")
def small_lateral():
    from controlbench.scenes import PathSpec, RenderSpec, render_clip

    return render_clip("indoor_room", 1, PathSpec("lateral", "slow", 9, seed=1), RenderSpec(64, 2))


def rng(seed=0):
    return np.random.default_rng(seed)


def backward_warp(img_next, flow):
    """Frame t reconstructed from frame t+1 and the forward flow t -> t+1 (bilinear)."""
    import cv2

    h, w = flow.shape[:2]
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(np.asarray(img_next, np.float32), jj + flow[..., 0], ii + flow[..., 1], cv2.INTER_LINEAR)


@pytest.fixture(scope="session")
def tiny_profile(tmp_path_factory):
    """The committed 49-frame fixture profiled once with the smoke preset (oracle cameras); tests copy it
    before they change anything."""
    out = tmp_path_factory.mktemp("tiny") / "p"
    assert geot2v_main(["profile", str(FIX / "frames"), "--preset", "smoke", "--gt", str(FIX / "gt.npz"),
                        "--out", str(out)]) == 0
    return out


# the ControlBench validations the semantics tests read: fixture name -> (suite spec, preset, needs real data)
VALIDATIONS = {"validated": ("smoke", "smoke", False), "estimated": ("smoke-estimated", "smoke:camera=colmap", True)}
BACKGROUND = pytest.StashKey()  # the run's BackgroundValidations
THREADS = pytest.StashKey()  # the main process's torch threads before the validations started


@pytest.hookimpl(trylast=True)  # after -m / -k deselection: only what will run
def pytest_collection_modifyitems(session, config, items):
    """Start the validations the selected tests read in a child process (tests/background.py) and move
    those tests to the end, so that the rest of the run shares the cores with the validations."""
    needs = {n for item in items for n in VALIDATIONS if n in getattr(item, "fixturenames", ())}
    needs -= {n for n in needs if VALIDATIONS[n][2] and not (DATA / "real_static").exists()}
    if not needs or config.option.collectonly:
        return
    from tests.background import BackgroundValidations, Validation

    real = str(DATA / "real_static") if (DATA / "real_static").exists() else ""
    root = config._tmp_path_factory.mktemp("validations")  # what the tmp_path_factory fixture hands out
    jobs = [Validation(n, VALIDATIONS[n][0], VALIDATIONS[n][1], real) for n in VALIDATIONS if n in needs]
    config.stash[BACKGROUND] = BackgroundValidations(root, jobs)
    # the child's two single-threaded workers take the cores the main process's kernels would spread over:
    # its tests run on one thread meanwhile (an OpenMP team on a busy core spin-waits)
    config.stash[THREADS] = torch.get_num_threads()
    torch.set_num_threads(1)
    last = [i for i in items if needs & set(getattr(i, "fixturenames", ()))]
    items[:] = [i for i in items if i not in last] + last


def pytest_unconfigure(config):
    bg = config.stash.get(BACKGROUND, None)
    if bg is not None:
        bg.close()


def _validation(request, name: str):
    bg = request.config.stash.get(BACKGROUND, None)
    if bg is None or name not in bg.names:  # selected in a way the collection hook did not see
        from tests.background import BackgroundValidations, Validation

        real = str(DATA / "real_static") if (DATA / "real_static").exists() else ""
        spec, preset, _ = VALIDATIONS[name]
        bg = BackgroundValidations(request.config._tmp_path_factory.mktemp(name), [Validation(name, spec, preset, real)])
    out = bg.result(name)
    if bg.proc.poll() is not None and THREADS in request.config.stash:  # every validation done: all cores back
        torch.set_num_threads(request.config.stash[THREADS])
    return out


@pytest.fixture(scope="session")
def validated(request):
    """The smoke suite (procedural scenes, one real clip when present, one control of each family) validated
    with the smoke preset's oracle cameras: ``(root, exit status)``, ``root/validate`` the validation run."""
    return _validation(request, "validated")


@pytest.fixture(scope="session")
def estimated(request, shared_data):
    """The estimated-camera smoke suite validated with COLMAP cameras (what users' clips get): ``(root, exit
    status, validation.json)``."""
    import json

    root, rc = _validation(request, "estimated")
    return root, rc, json.loads((root / "validate" / "validation.json").read_text())
