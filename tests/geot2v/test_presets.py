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


def test_a_switched_camera_brings_its_companion_settings():
    """``smoke:camera=colmap`` is the smoke preset with the COLMAP settings measured for it: they
    come with the camera, stay out of the name, and a setting given beside them wins and is named;
    the other presets and the smoke preset's own cameras are untouched."""
    from geot2v.config import config_dict
    from geot2v.io.atomic import hash_obj
    from geot2v.presets import CAMERA_COMPANIONS, get_preset, preset_spec

    companions = CAMERA_COMPANIONS[("smoke", "colmap")]
    p = get_preset("smoke:camera=colmap")
    assert p.name == "smoke:camera=colmap" and get_preset(p.name) == p
    assert p.camera_size == companions["camera_size"] == 384
    assert p.camera_config == {"first_octave": 0, "overlap": 10}
    # the companion's own value given again names nothing new; another value is named and wins
    assert preset_spec("smoke", ["camera=colmap", "camera_config.overlap=10"]) == p.name
    q = get_preset(preset_spec("smoke", ["camera=colmap", "camera_size=256"]))
    assert q.name == "smoke:camera=colmap,camera_size=256" and get_preset(q.name) == q
    assert q.camera_size == 256 and q.camera_config == p.camera_config
    assert hash_obj(config_dict(q)) != hash_obj(config_dict(p))
    # no companions where none is declared: the smoke preset's oracle, another camera, another
    # preset's COLMAP
    assert get_preset("smoke").camera_config == {} and get_preset("smoke").camera_size == 256
    assert get_preset("smoke:camera=vggt").camera_config == {}
    assert get_preset("offline:camera=colmap") == get_preset("offline")
