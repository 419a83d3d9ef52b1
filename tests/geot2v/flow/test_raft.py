"""RAFT-Large's loading and plumbing with random weights."""

import numpy as np
import pytest

from geot2v.errors import WeightsMissing
from tests.helpers import textured


def test_raft_plumbing_with_random_weights_and_missing_file(tmp_path, monkeypatch):
    pytest.importorskip("torchvision")
    from geot2v.flow.raft import RAFTLarge

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.delenv("GEOT2V_WEIGHTS", raising=False)
    with pytest.raises(WeightsMissing, match="raft_large_C_T_SKHT_V2-ff5fadd5.pth"):
        RAFTLarge(weights_dir=tmp_path)
    (tmp_path / "raft_large_C_T_SKHT_V2-ff5fadd5.pth").write_bytes(b"not the weights")
    with pytest.raises(WeightsMissing, match="does not verify"):
        RAFTLarge(weights_dir=tmp_path)
    r = RAFTLarge(random_init=True, device="cpu", num_flow_updates=2)
    f = r(textured(64, 64), textured(64, 64, 1))
    assert f.shape == (64, 64, 2) and f.dtype == np.float32 and np.isfinite(f).all()
    assert "random-init" in r.version
