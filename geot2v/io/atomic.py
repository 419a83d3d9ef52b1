"""Atomic writes and content hashes.

Every file this project writes goes through a temporary name in the same directory followed by
``os.replace``, so a killed process never leaves a half-written result under its final name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from geot2v.errors import InputError


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """The sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    """The sha256 of ``data`` (hex)."""
    return hashlib.sha256(data).hexdigest()


def _jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays and non-finite floats into strict-JSON values (NaN -> null)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def canonical_json(obj: Any) -> str:
    """Deterministic JSON text (sorted keys, NaN as null): the basis of every config hash."""
    return json.dumps(_jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def hash_obj(obj: Any) -> str:
    """A short stable hash of a JSON-able object (canonical JSON): cache keys and config hashes."""
    return sha256_bytes(canonical_json(obj).encode())[:16]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` only if the block
    succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp makes 0600; a result gets the user's umask (0644 by default)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as e:  # a full disk's ENOSPC names no file: name the one being written
        if e.filename is None:
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


def _umask() -> int:
    """The process's umask (read by setting it and putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (a temporary name, then ``os.replace``)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (NaN as null)."""
    text = json.dumps(_jsonable(obj), indent=2, sort_keys=True, allow_nan=False)
    write_bytes(path, (text + "\n").encode())


def _refuse_constant(name: str):
    raise ValueError(f"non-finite number {name}")


def read_json(path: str | os.PathLike, finite: bool = False) -> Any:
    """The JSON document at ``path``; an :class:`InputError` naming the file when it cannot be one.
    ``finite``: a ``NaN`` or ``Infinity`` literal (which this project never writes: NaN is null) is
    refused too."""
    try:
        with open(path) as f:
            return json.load(f, parse_constant=_refuse_constant) if finite else json.load(f)
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, not a JSON file") from None
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except (UnicodeDecodeError, OSError) as e:
        raise InputError(path, f"cannot read JSON ({type(e).__name__}: {e})") from None
    except ValueError as e:  # a refused constant
        raise InputError(
            path, f"not a file of this project: {e} (NaN is written as null)"
        ) from None


def _read_parquet(path: str | os.PathLike, reader):
    """``reader(path)`` of a parquet file; an :class:`InputError` naming the file when it is not
    one."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "file not found" if not p.exists() else "not a file")
    try:
        return reader(p)
    # pyarrow raises ArrowInvalid, OSError and others for foreign or truncated files
    except Exception as e:
        raise InputError(p, f"not a readable parquet table ({type(e).__name__}: {e})") from None


def read_parquet_rows(path: str | os.PathLike) -> list[dict]:
    """A parquet file's rows as dicts (pyarrow's types: None where a value is missing)."""
    import pyarrow.parquet as pq  # heavy

    return _read_parquet(path, lambda p: pq.read_table(p).to_pylist())


def read_parquet_table(path: str | os.PathLike):
    """A parquet file as a pandas DataFrame."""
    import pandas as pd  # heavy

    return _read_parquet(path, pd.read_parquet)


def append_json(path: str | os.PathLike, entry: Any) -> None:
    """``entry`` appended to the JSON list at ``path`` (a new list where there is no file), written
    atomically: the benchmarks' result files, one entry per run."""
    prev = read_json(path) if Path(path).exists() else []
    if not isinstance(prev, list):
        raise InputError(path, f"not a JSON list (a {type(prev).__name__}); cannot append to it")
    write_json(path, prev + [entry])


# deflate level of write_npz: on a 49-frame 256^2 uint8 clip (the static stage's three render sets)
# level 1 takes 0.39 s for 7.7 MiB where numpy's savez_compressed (level 6) takes 2.64 s for 5.4 MiB
NPZ_LEVEL = 1


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """A standard compressed ``.npz`` (``np.load`` reads it), written atomically, deflate level
    :data:`NPZ_LEVEL`, no pickled objects."""
    with atomic_path(path, suffix=".npz") as tmp:
        with zipfile.ZipFile(
            tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=NPZ_LEVEL
        ) as zf:
            for name, a in arrays.items():
                with zf.open(name + ".npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)


def read_npz(path: str | os.PathLike) -> dict:
    """Every array of an ``.npz`` file, read now (so a truncated file fails here, not later); no
    pickles."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Build a directory under a temporary name; it appears at ``path`` only when complete."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def safe_join(root: str | os.PathLike, name: str) -> Path:
    """Join ``name`` (a clip id from a manifest) under ``root``, refusing anything that escapes it.

    >>> safe_join("/tmp/run", "model_a/p01_0").as_posix()
    '/tmp/run/model_a/p01_0'
    >>> safe_join("/tmp/run", "../etc")
    Traceback (most recent call last):
    ...
    geot2v.errors.InputError: ../etc: id escapes the output directory /tmp/run
    """
    root_p = Path(root).resolve()
    if not name or name.startswith(("/", "\\")) or "\x00" in name:
        raise InputError(name, f"id escapes the output directory {root}")
    parts = Path(name).parts
    if any(p in ("..", "") for p in parts):
        raise InputError(name, f"id escapes the output directory {root}")
    out = (root_p / name).resolve()
    if root_p != out and root_p not in out.parents:
        raise InputError(name, f"id escapes the output directory {root}")
    return out
