"""``controlbench ls``: the control families, scene kinds, camera paths and suite presets."""

from __future__ import annotations

from controlbench.cli.build import real_line, source_lines
from geot2v.errors import InputError


def add(sub) -> None:
    """``controlbench ls``."""
    s = sub.add_parser(
        "ls",
        help="list control families, scene kinds, paths, presets and their real sub-trajectories",
    )
    s.add_argument("--real-root", default=None, help="override the specs' real.root")
    s.set_defaults(fn=run)


def run(a) -> int:
    """List what a suite can be built from, with each preset's public-real plan."""
    from controlbench.scenes import PATH_FAMILIES, SCENE_KINDS, SPEEDS  # startup
    from controlbench.suite import PRESETS, load_spec, plan_jobs  # startup
    from controlbench.transforms import CONTROLS  # startup

    print("control families:")
    for c in CONTROLS.values():
        ps = (
            ", ".join(f"{k}={v.default} [{v.lo},{v.hi}]" for k, v in c.params.items())
            or "no parameters"
        )
        print(f"  {c.name:16s} {'(qualitative) ' if c.qualitative else ''}{c.doc}; {ps}")
    print("scene kinds:  " + ", ".join(SCENE_KINDS))
    print("camera paths: " + ", ".join(PATH_FAMILIES) + "  speeds: " + ", ".join(SPEEDS))
    print("presets:")
    every, slow = {}, {}
    for p in PRESETS:
        s = load_spec(p)
        try:
            note = plan_jobs(s, real_root=a.real_root)[1].get("real", {})
            real = real_line(note)
            if note.get("max_flow"):  # every plan surveys every source: the first ceiling's
                slow = slow or note
            else:
                every = note if len(note.get("kinds", {})) > len(every.get("kinds", {})) else every
        except InputError as e:  # a spec that requires real sources where there are none
            real = f"public real: {e.problem}"
        print(f"  {p:14s} {s.description}\n  {'':14s} {real}")
    if every:
        total = sum(k["distinct"] for k in every["kinds"].values())
        print(
            f"real sources (kind, frames, split, distinct "
            f"49-frame sub-trajectories at the widest spec's strides; "
            f"{total} in all):"
        )
        print("\n".join(source_lines(every, slow)))
    return 0
