"""Panel manifests (CSV or parquet), one row per clip.

Schema (``clip_id`` and ``path`` required; the rest optional, empty where unknown):

==============  ==============================================================================
clip_id         unique id; becomes RUN/clips/<clip_id>/ (must stay inside RUN)
path            video file, animated image or frame folder (relative to the manifest's folder)
model           model (or ControlBench family as ``controlbench:<family>``)
prompt_id       prompt identifier; ``prompt``: its text (drives A8 prompt-family compliance)
category        object-centric | indoor | outdoor | appearance-stress
speed           slow | fast
seed            generation seed (integer)
gt_path         ControlBench ground truth (.npz), enables the oracle camera backend
base_clip_id    for ControlBench controls: the untransformed source clip
geco_fused      optional per-clip GeCo fused inconsistency score
==============  ==============================================================================
"""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path

from geot2v.errors import InputError
from geot2v.io.atomic import atomic_path, read_parquet_rows

COLUMNS = (
    "clip_id",
    "path",
    "model",
    "prompt_id",
    "prompt",
    "category",
    "speed",
    "seed",
    "gt_path",
    "base_clip_id",
    "family",
    "geco_fused",
)
CATEGORIES = ("object-centric", "indoor", "outdoor", "appearance-stress")
MEDIA = {".mp4", ".webm", ".mov", ".mkv", ".avi", ".gif", ".webp"}


def _norm_row(r: dict) -> dict:
    out = {k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS}
    for k, v in r.items():
        if k not in out:
            out[k] = v
    return out


def read_manifest(path) -> tuple[list[dict], list[dict]]:
    """(valid rows, rejected rows with a ``reason``). Relative paths resolve against the file."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, "manifest not found")
    if p.suffix == ".parquet":
        raw = read_parquet_rows(p)
    elif p.suffix in (".csv", ".tsv"):
        try:
            with open(p, newline="", encoding="utf-8") as f:
                raw = list(csv.DictReader(f, delimiter="\t" if p.suffix == ".tsv" else ","))
        except (UnicodeDecodeError, csv.Error, OSError) as e:
            raise InputError(p, f"not a readable CSV manifest ({type(e).__name__}: {e})") from None
        long = next((i for i, r in enumerate(raw, start=2) if None in r), None)
        if long is not None:  # a row longer than the header: a stray delimiter or a broken quote
            raise InputError(
                p,
                f"row {long} has more fields than the header "
                f"(an unclosed quote or a stray delimiter?)",
            )
        spans = next(
            (
                i
                for i, r in enumerate(raw, start=2)
                if any(isinstance(v, str) and "\n" in v for v in r.values())
            ),
            None,
        )
        # a quote left open takes the lines after it into one field: rows lost unseen
        if spans is not None:
            raise InputError(
                p,
                f"row {spans} has a field running over several lines (an unclosed quote?): "
                "the rows after it would be read as part of it",
            )
    else:
        raise InputError(p, "manifest must be .csv, .tsv or .parquet")
    if not raw:
        raise InputError(p, "manifest has no rows")
    if "path" not in raw[0]:
        raise InputError(p, f"manifest lacks the required column 'path' (has: {', '.join(raw[0])})")
    good, bad, seen = [], [], {}
    for i, r in enumerate(raw, start=2 if p.suffix != ".parquet" else 0):
        r = _norm_row(r)
        raw_id = str(r["clip_id"] or "").strip() or _default_id(r)
        cid, why = normalize_clip_id(raw_id)
        r["clip_id"] = cid
        if not why and not str(r["path"]).strip():
            why = "empty path"
        elif not why and not cid:
            why = "no clip_id and no model/prompt_id to derive one"
        elif not why and cid in seen:
            first_row, first_id = seen[cid]
            why = (
                f"clip_id {raw_id!r} names the same folder "
                f"clips/{cid} as {first_id!r} (row {first_row}); "
                f"ids must differ after normalisation"
            )
        elif str(r["seed"]).strip() not in ("",) and not re.fullmatch(
            r"-?\d+", str(r["seed"]).strip()
        ):
            why = f"seed {r['seed']!r} is not an integer"
        if why:
            bad.append({"row": i, "clip_id": cid, "reason": why, **{k: r[k] for k in ("path",)}})
            continue
        seen[cid] = (i, raw_id)
        for k in ("path", "gt_path"):
            if r[k] and not os.path.isabs(str(r[k])):
                r[k] = str((p.parent / str(r[k])).resolve())
        good.append(r)
    return good, bad


# bytes of one part of a clip id: a folder name, with room for the writers' temporary suffixes
MAX_ID_PART = 200


def normalize_clip_id(cid: str) -> tuple[str, str | None]:
    """The id's canonical POSIX form (empty and ``.`` parts dropped) and, where it cannot name a
    folder of its own under ``RUN/clips``, why (``..`` parts, absolute paths, backslashes, nothing
    left).

    >>> [normalize_clip_id(x)[0] for x in ("d", "d/", "./d", "a//b", "a/./b")]
    ['d', 'd', 'd', 'a/b', 'a/b']
    >>> normalize_clip_id(".")[1], normalize_clip_id("a/../b")[1]
    ("clip_id '.' names no folder of its own", "clip_id 'a/../b' has a '..' part")
    """
    if not cid:
        return "", None
    if cid.startswith("/") or "\\" in cid or any(ord(c) < 32 for c in cid):
        return (
            cid,
            f"clip_id {cid!r} must be a relative POSIX path "
            f"without control characters (an unclosed quote?)",
        )
    parts = [x for x in cid.split("/") if x not in ("", ".")]
    if ".." in parts:
        return cid, f"clip_id {cid!r} has a '..' part"
    if any(len(x.encode()) > MAX_ID_PART for x in parts):
        return cid, (
            f"clip_id {cid[:40]!r}... has a part longer than "
            f"{MAX_ID_PART} bytes (a file name holds "
            f"at most 255)"
        )
    if not parts:
        return cid, f"clip_id {cid!r} names no folder of its own"
    return "/".join(parts), None


def _default_id(r: dict) -> str:
    if r.get("model") and r.get("prompt_id"):
        seed = f"_{r['seed']}" if str(r.get("seed", "")) != "" else ""
        return f"{r['model']}/{r['prompt_id']}{seed}"
    return ""


def write_manifest(rows: list[dict], path) -> None:
    """Write manifest rows as CSV or parquet (by the file's suffix), atomically."""
    p = Path(path)
    cols = list(COLUMNS) + sorted({k for r in rows for k in r} - set(COLUMNS))
    if p.suffix == ".parquet":
        import pyarrow as pa  # heavy
        import pyarrow.parquet as pq  # heavy

        with atomic_path(p, suffix=".parquet") as tmp:
            pq.write_table(
                pa.Table.from_pylist([{c: str(r.get(c, "")) for c in cols} for r in rows]), tmp
            )
        return
    with atomic_path(p, suffix=".csv") as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols)
            w.writeheader()
            for r in rows:
                w.writerow({c: r.get(c, "") for c in cols})


def infer_speed(prompt: str) -> str:
    """``fast``, ``slow`` or empty from a prompt's wording (A2's slow/fast split)."""
    p = (prompt or "").lower()
    fast = re.search(r"\b(fast|quick\w*|rapid\w*|swift\w*|dynamic)\b", p)
    slow = re.search(r"\b(slow\w*|gentle|gently|deliberate\w*|leisurely|steady)\b", p)
    return "fast" if fast and not slow else "slow" if slow and not fast else ""


def load_prompts(tsv) -> dict[str, str]:
    """``path -> prompt`` from a TSV with ``path`` and ``prompt`` columns (the shared MANIFEST.tsv):
    ``path`` names a clip by its last parts (``MODEL/FILE`` or ``generated/MODEL/FILE``). A file
    that lacks either column is a one-line :class:`InputError` naming what is missing."""
    p = Path(tsv)
    try:
        with open(p, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f, delimiter="\t")
            missing = [c for c in ("path", "prompt") if c not in (reader.fieldnames or [])]
            if missing:
                raise InputError(
                    p,
                    f"a prompts table needs the tab-separated columns path and prompt; it lacks "
                    f"{' and '.join(missing)} "
                    f"(has: {', '.join(reader.fieldnames or []) or 'no header'})",
                )
            rows = list(reader)
    except FileNotFoundError:
        raise InputError(p, "prompts table not found") from None
    except (UnicodeDecodeError, csv.Error, OSError) as e:
        raise InputError(p, f"not a readable prompts table ({type(e).__name__}: {e})") from None
    return {
        r["path"].strip().strip("/"): r["prompt"].strip()
        for r in rows
        if r.get("prompt") and r.get("path")
    }


def manifest_from_layout(root=None, prompts_tsv=None, suite=None) -> list[dict]:
    """Rows from ``root/MODEL/PROMPTID_SEED.ext`` (or any media file name, seed 0), from the GeCo
    layout ``root/CATEGORY/PROMPTID_SEED/frame_*.png``, and/or a built ControlBench suite."""
    rows = []
    prompts = load_prompts(prompts_tsv) if prompts_tsv else {}
    if root:
        root = Path(root)
        if not root.is_dir():
            raise InputError(root, "not a directory")
        for model_dir in sorted(d for d in root.iterdir() if d.is_dir()):
            for item in sorted(model_dir.iterdir()):
                is_frames = item.is_dir() and any(item.glob("frame_*.png"))
                if not (is_frames or item.suffix.lower() in MEDIA):
                    continue
                stem = item.name if is_frames else item.stem
                m = re.fullmatch(r"(.+)_(\d+)", stem)
                pid, seed = (m.group(1), int(m.group(2))) if m else (stem, 0)
                rel = "/".join(item.parts[-3:])  # e.g. generated/<model>/<file>
                prompt = prompts.get(rel) or prompts.get("/".join(item.parts[-2:])) or ""
                cat = model_dir.name if is_frames and model_dir.name in CATEGORIES else ""
                model = model_dir.name if not is_frames else "geco"
                # the path as the user named it (absolute, links kept): a manifest says what was
                # given
                rows.append(
                    _norm_row(
                        {
                            "clip_id": f"{model}/{pid}_{seed}",
                            "path": os.path.abspath(item),
                            "model": model,
                            "prompt_id": pid,
                            "prompt": prompt,
                            "category": cat,
                            "speed": infer_speed(prompt),
                            "seed": seed,
                        }
                    )
                )
    if suite:
        suite = Path(suite)
        mp = suite / "manifest.parquet"
        if not mp.exists():
            raise InputError(mp, "not a built ControlBench suite (no manifest.parquet)")
        for r in read_parquet_rows(mp):
            try:
                rows.append(
                    _norm_row(
                        {
                            "clip_id": f"controlbench/{r['clip_id']}",
                            "path": str((suite / r["video_path"]).resolve()),
                            "model": f"controlbench:{r['family']}",
                            "prompt_id": r["clip_id"],
                            "family": r["family"],
                            "gt_path": str((suite / r["gt_path"]).resolve()),
                            "seed": r["seed"],
                            "base_clip_id": f"controlbench/{r['base_clip_id']}"
                            if r["base_clip_id"]
                            else "",
                            "speed": r.get("speed", ""),
                        }
                    )
                )
            except (KeyError, TypeError) as e:
                raise InputError(
                    mp, f"not a ControlBench suite manifest (a row lacks {e})"
                ) from None
    if not rows:
        raise InputError(root or suite or ".", "no clips found")
    return rows
