"""Preset settings and their canonical names."""

import pytest

from geot2v.errors import SpecError


def test_preset_settings_give_one_canonical_name():
    """--set FIELD=VALUE: the changed preset is named by its settings (sorted, defaults dropped),
    the name parses back to the same preset, and a wrong field or type is a SpecError naming it."""

    from geot2v.config import config_dict
    from geot2v.io.atomic import hash_obj
    from geot2v.presets import get_preset, preset_spec

    spec = preset_spec(
        "offline", ["train.tf32=true", "train.densify_grad_threshold=2e-4", "heldout_every=0"]
    )
    assert spec == "offline:train.densify_grad_threshold=0.0002,train.tf32=True"
    assert (
        preset_spec("offline", ["train.tf32=True", "train.densify_grad_threshold=0.0002"]) == spec
    )
    assert preset_spec("offline", ["train.tf32=false"]) == "offline"  # the preset's own value
    p, base = get_preset(spec), get_preset("offline")
    assert p.name == spec and get_preset(p.name) == p and preset_spec(spec) == spec
    assert (
        p.train.tf32
        and p.train.densify_grad_threshold == 2e-4
        and p.train.iterations == base.train.iterations
    )
    assert p.camera == base.camera and hash_obj(config_dict(p)) != hash_obj(config_dict(base))
    assert get_preset(preset_spec("smoke", ["camera=colmap"])).camera == "colmap"
    assert preset_spec("smoke", ["camera=colmap"]) == "smoke:camera=colmap"
    for bad, why in (
        ("train.nope=1", "not a settable field"),
        ("train.tf32=1", "expected bool"),
        ("train.iterations=1.5", "expected int"),
        ("distances=dssim", "only scalar fields"),
        ("name=x", "not a settable field"),
        ("tf32", "not FIELD=VALUE"),
    ):
        with pytest.raises(SpecError, match=why):
            preset_spec("offline", [bad])


def test_an_unknown_backend_is_refused_when_the_preset_is_named():
    import pytest

    from geot2v.errors import SpecError
    from geot2v.presets import preset_spec

    with pytest.raises(SpecError, match="unknown camera backend 'bogus'"):
        preset_spec("smoke", ["camera=bogus"])
    with pytest.raises(SpecError, match="did you mean raft"):
        preset_spec("smoke", ["cemr_flows='dis+rafft'"])
    with pytest.raises(SpecError, match="unknown rasterizer backend 'cuda'.*auto, torch, cpu"):
        preset_spec("smoke", ["rasterizer=cuda"])
    assert preset_spec("smoke", ["rasterizer=torch"]) == "smoke:rasterizer=torch"
