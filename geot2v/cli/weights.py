"""``geot2v weights``: which pretrained checkpoints are present, and where each is looked for."""

from __future__ import annotations


def add(sub) -> None:
    """``geot2v weights``."""
    w = sub.add_parser("weights", help="list which pretrained weights are present")
    w.add_argument("--weights-dir", default=None)
    w.set_defaults(fn=run)


def run(a) -> int:
    """Print, for each known checkpoint, whether it is present and where (or what is missing)."""
    from geot2v.weights import weights_status  # startup

    for w in weights_status(a.weights_dir):
        print(f"{'present' if w['present'] else 'missing':8s} {w['key']:11s} {w['name']}")
        print(
            "         "
            + (w["path"] + "  sha256 " + w["sha256"][:16] if w["present"] else w["error"])
        )
    return 0
