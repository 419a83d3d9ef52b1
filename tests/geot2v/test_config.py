"""Config integrity: every field of every hashed config declares its role, and the presets' hashes
are pinned, so that no change moves a hash (and voids the validations that vouch for it)
silently."""

import dataclasses

import pytest

from geot2v.config import LABEL, RESULT, Later, config_dict, hash_roles
from geot2v.io.atomic import hash_obj
from geot2v.presets import PRESETS, Preset, get_preset

# The presets' config hashes. Change one only on purpose, in the same commit as the change that
# moves it, and say in that commit which validations (reports/controlbench/*) it voids.
PINNED = {
    "paper": "2e8dda3cfbb38516",
    "offline": "ed9f2e987127eec5",
    # the deformation-discipline thresholds (voids the smoke validations before it)
    "smoke": "9a709dd6ee54a76f",
}


def _config_classes(cls=Preset, seen=None) -> list[type]:
    """``cls`` and every config dataclass reachable through its fields' defaults."""
    seen = [] if seen is None else seen
    if cls in seen:
        return seen
    seen.append(cls)
    for f in dataclasses.fields(cls):
        default = (
            f.default
            if f.default is not dataclasses.MISSING
            else (f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        )
        if dataclasses.is_dataclass(default):
            _config_classes(type(default), seen)
    return seen


def test_every_hashed_config_field_declares_its_role():
    classes = _config_classes()
    assert {c.__name__ for c in classes} >= {"Preset", "TrainConfig", "GateConfig", "FairFormat"}
    for cls in classes:
        roles = hash_roles(cls)  # raises naming any undeclared field
        assert set(roles) == {f.name for f in dataclasses.fields(cls)}


def test_an_undeclared_field_is_refused():
    @dataclasses.dataclass(frozen=True)
    class Cfg:
        a: int = 1
        b: int = 2
        HASHED = {"a": RESULT}

    with pytest.raises(TypeError, match=r"undeclared \['b'\]"):
        config_dict(Cfg())
    Cfg.HASHED = {"a": RESULT, "b": "maybe"}
    with pytest.raises(TypeError, match="not RESULT, LABEL or Later"):
        config_dict(Cfg())


@pytest.mark.parametrize("name", sorted(PINNED))
def test_preset_hashes_are_pinned(name):
    assert set(PINNED) == set(PRESETS), "pin the hash of every preset"
    assert hash_obj(config_dict(get_preset(name))) == PINNED[name]


def test_later_fields_are_hashed_only_away_from_their_neutral_value():
    """A field added after results were cached leaves the hash unchanged at the value that
    reproduces the old behaviour, and changes it at any other value; RESULT and LABEL fields always
    change it."""
    base = get_preset("offline")
    h0 = hash_obj(config_dict(base))
    for cls, owner in (
        (Preset, None),
        (type(base.train), "train"),
        (type(base.gate), "gate"),
        (type(base.fmt), "fmt"),
    ):
        for name, role in hash_roles(cls).items():
            current = getattr(getattr(base, owner) if owner else base, name)
            if isinstance(role, Later):
                assert current == role.neutral, (
                    f"{name}: the preset moved a later field off its neutral value"
                )
                assert name not in (
                    config_dict(getattr(base, owner)) if owner else config_dict(base)
                )
                continue
            assert role in (RESULT, LABEL)
            other = _other_value(current)
            if other is None:
                continue
            if owner:
                changed = base.replace(
                    **{owner: dataclasses.replace(getattr(base, owner), **{name: other})}
                )
            else:
                changed = base.replace(**{name: other})
            assert hash_obj(config_dict(changed)) != h0, name
    flipped = base.replace(train=dataclasses.replace(base.train, cuda_graphs=True))
    assert (
        hash_obj(config_dict(flipped)) != h0
        and config_dict(flipped)["train"]["cuda_graphs"] is True
    )


def _other_value(v):
    if isinstance(v, bool):
        return not v
    if isinstance(v, (int, float)):
        return v + 1
    if isinstance(v, str):
        return {"auto": "head"}.get(v, v + "x")  # FairFormat.temporal takes only its policies
    if isinstance(v, tuple):
        return v + ("x",)
    if isinstance(v, dict):
        return {**v, "x": 1}
    if v is None:
        return 1.0
    return None  # nested configs: their own fields are varied above
