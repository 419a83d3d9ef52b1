"""Pretrained weights: where to look, how to verify, and the error when they are missing.

Nothing is ever downloaded. A backend asks :func:`find_weights` for a :class:`WeightSpec`; the
search order is the explicit ``weights_dir``, ``$GEOT2V_WEIGHTS``, ``$TORCH_HOME/hub/checkpoints``
(default ``~/.cache/torch/hub/checkpoints``), the Hugging Face cache, and for the LPIPS heads the
installed ``lpips`` package. A file is accepted only if its sha256 starts with the spec's prefix
(torchvision names its files after that prefix); a file whose publisher gives no hash is accepted
only if it loads (``torch.load(weights_only=True)``, memory-mapped) as a state dict holding the
spec's ``probe_keys``, so random bytes under the right name fail before any clip runs, not after a
fit.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from geot2v.errors import WeightsMissing
from geot2v.io.atomic import sha256_file
from geot2v.metrics.lpips import LPIPSAlex


@dataclass(frozen=True)
class WeightSpec:
    """A pretrained weight file: its name, filename, published hash prefix, source and probe
    keys."""

    name: str
    filename: str
    sha256_prefix: str  # "" when the publisher gives no hash
    source: str
    hf_repo: str = ""  # e.g. facebook/VGGT-1B for the Hugging Face cache layout
    package_path: str = ""  # "lpips:weights/v0.1/alex.pth"
    probe_keys: tuple = ()  # key prefixes a file without a published hash must hold (its probe)

    @property
    def expected(self) -> str:
        """What the file must hash to, as told to a user."""
        return (
            f"sha256 {self.sha256_prefix}..."
            if self.sha256_prefix
            else "no published hash; sha256 recorded"
        )


RAFT_LARGE = WeightSpec(
    "RAFT-Large (torchvision, C_T_SKHT_V2)",
    "raft_large_C_T_SKHT_V2-ff5fadd5.pth",
    "ff5fadd5",
    "https://download.pytorch.org/models/raft_large_C_T_SKHT_V2-ff5fadd5.pth",
)
ALEXNET = WeightSpec(
    "AlexNet backbone for LPIPS (torchvision)",
    "alexnet-owt-7be5be79.pth",
    "7be5be79",
    "https://download.pytorch.org/models/alexnet-owt-7be5be79.pth",
)
LPIPS_ALEX = WeightSpec(
    "LPIPS v0.1 AlexNet linear heads",
    "alex.pth",
    "",
    "the lpips package (pip install lpips), file lpips/weights/v0.1/alex.pth",
    package_path="lpips:weights/v0.1/alex.pth",
    probe_keys=("lin0.", "lin4."),
)
VGGT_1B = WeightSpec(
    "VGGT-1B",
    "model.pt",
    "",
    "https://huggingface.co/facebook/VGGT-1B (model.pt)",
    hf_repo="facebook/VGGT-1B",
    probe_keys=("aggregator.", "camera_head."),
)

ALL = {"raft_large": RAFT_LARGE, "alexnet": ALEXNET, "lpips_alex": LPIPS_ALEX, "vggt": VGGT_1B}


def search_dirs(weights_dir: str | os.PathLike | None = None) -> list[Path]:
    """Where weights are looked for, in order: ``weights_dir``, ``$GEOT2V_WEIGHTS``, the torch and
    Hugging Face caches."""
    dirs = []
    if weights_dir:
        dirs.append(Path(weights_dir))
    if os.environ.get("GEOT2V_WEIGHTS"):
        dirs.append(Path(os.environ["GEOT2V_WEIGHTS"]))
    torch_home = Path(os.environ.get("TORCH_HOME", Path.home() / ".cache" / "torch"))
    dirs.append(torch_home / "hub" / "checkpoints")
    return dirs


def _candidates(spec: WeightSpec, weights_dir) -> list[Path]:
    c = [d / spec.filename for d in search_dirs(weights_dir)]
    if spec.hf_repo:
        hf = Path(os.environ.get("HF_HOME", Path.home() / ".cache" / "huggingface")) / "hub"
        snap = hf / ("models--" + spec.hf_repo.replace("/", "--")) / "snapshots"
        if snap.exists():
            c += sorted(snap.glob(f"*/{spec.filename}"))
    if spec.package_path:
        pkg, rel = spec.package_path.split(":")
        try:
            s = importlib.util.find_spec(pkg)
            if s and s.origin:
                c.append(Path(s.origin).parent / rel)
        except (ImportError, ValueError):
            pass
    return c


def probe(spec: WeightSpec, path: Path) -> str | None:
    """Why ``path`` is not a state dict holding every prefix of ``spec.probe_keys`` (None when it
    is)."""
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # unpickling, zip and mmap errors alike mean "not this checkpoint"
        try:  # mmap needs torch's zip format; an older-format file is read whole
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:
            return f"does not load as a checkpoint ({type(e).__name__})"
    if isinstance(sd, dict) and isinstance(sd.get("state_dict"), dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not sd:
        return "is not a state dict"
    missing = [k for k in spec.probe_keys if not any(str(x).startswith(k) for x in sd)]
    return f"lacks the {', '.join(missing)}* weights" if missing else None


def find_weights(spec: WeightSpec, weights_dir=None) -> tuple[Path, str]:
    """Path and full sha256 of a verified weight file, or :class:`WeightsMissing`."""
    searched = []
    for p in _candidates(spec, weights_dir):
        searched.append(str(p))
        if p.is_file():
            h = sha256_file(p)
            if spec.sha256_prefix and not h.startswith(spec.sha256_prefix):
                raise WeightsMissing(
                    spec.name,
                    spec.filename,
                    [f"{p} (sha256 {h[:8]}... does not verify)"],
                    spec.expected,
                    spec.source,
                )
            why = probe(spec, p) if not spec.sha256_prefix and spec.probe_keys else None
            if why:
                raise WeightsMissing(
                    spec.name, spec.filename, [f"{p} ({why})"], spec.expected, spec.source
                )
            return p, h
    raise WeightsMissing(spec.name, spec.filename, searched, spec.expected, spec.source)


def find_all(specs, weights_dir=None) -> dict[str, str]:
    """``{filename: sha256}`` of every spec's verified file; one :class:`WeightsMissing` naming
    every file that is missing or does not verify (not only the first)."""
    found, errors = {}, []
    for spec in specs:
        try:
            found[spec.filename] = find_weights(spec, weights_dir)[1]
        except WeightsMissing as e:
            errors.append(e)
    if len(errors) == 1:
        raise errors[0]
    if errors:
        raise WeightsMissing.several(errors)
    return found


def weights_status(weights_dir=None) -> list[dict]:
    """What is present (for ``geot2v weights``)."""
    out = []
    for key, spec in ALL.items():
        try:
            p, h = find_weights(spec, weights_dir)
            out.append(
                {"key": key, "name": spec.name, "path": str(p), "sha256": h, "present": True}
            )
        except WeightsMissing as e:
            out.append({"key": key, "name": spec.name, "present": False, "error": str(e)})
    return out


def load_lpips(weights_dir=None, device: str = "cpu"):
    """LPIPS-AlexNet (:class:`geot2v.metrics.lpips.LPIPSAlex`) from its two weight files, found by
    :func:`find_all` (both missing files named at once) and loaded with ``weights_only=True``."""
    try:
        (pa, ha), (pl, hl) = (
            find_weights(ALEXNET, weights_dir),
            find_weights(LPIPS_ALEX, weights_dir),
        )
    except WeightsMissing:
        find_all([ALEXNET, LPIPS_ALEX], weights_dir)  # names every missing file at once
        raise
    return LPIPSAlex(
        torch.load(pa, map_location="cpu", weights_only=True),
        torch.load(pl, map_location="cpu", weights_only=True),
        {"alexnet": ha, "lpips_alex": hl},
        device=device,
    )
