"""Weight files: probes, and every missing one named at once."""

import numpy as np
import pytest
import torch

from geot2v.cli import main as geot2v_main
from geot2v.errors import WeightsMissing
from tests.helpers import FIX


def test_weights_without_a_published_hash_must_load_as_their_checkpoint(tmp_path):
    """Random bytes named alex.pth / model.pt fail up front (they used to pass and fail after the
    fit); a state dict with the expected keys passes."""

    from geot2v.weights import LPIPS_ALEX, VGGT_1B, find_weights

    (tmp_path / "alex.pth").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(WeightsMissing, match="does not load"):
        find_weights(LPIPS_ALEX, tmp_path)
    torch.save({"other.weight": torch.zeros(2)}, tmp_path / "model.pt")
    with pytest.raises(WeightsMissing, match="lacks the aggregator"):
        find_weights(VGGT_1B, tmp_path)
    torch.save(
        {f"lin{i}.model.1.weight": torch.zeros(1, 3, 1, 1) for i in range(5)}, tmp_path / "alex.pth"
    )
    p, h = find_weights(LPIPS_ALEX, tmp_path)
    assert p == tmp_path / "alex.pth" and len(h) == 64


def test_the_paper_preset_names_every_missing_file_at_once(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setenv("HF_HOME", str(tmp_path))
    monkeypatch.delenv("GEOT2V_WEIGHTS", raising=False)
    rc = geot2v_main(
        [
            "profile",
            str(FIX / "frames"),
            "--preset",
            "paper",
            "--out",
            str(tmp_path / "o"),
            "--weights-dir",
            str(tmp_path),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    for name in (
        "alexnet-owt-7be5be79.pth",
        "alex.pth",
        "raft_large_C_T_SKHT_V2-ff5fadd5.pth",
        "model.pt",
    ):
        assert name in err, name
