"""Atomic writes and the standard files they produce."""

import numpy as np
import pytest

from geot2v.errors import InputError


def test_write_npz_is_a_standard_npz_written_whole_or_not_at_all(tmp_path):
    """write_npz: np.load reads back every array with its dtype and shape (JSON strings and 0-d
    values included), the members are deflated at NPZ_LEVEL, and an array that would need pickling
    is refused without leaving a file behind."""
    import zipfile

    from geot2v.io.atomic import NPZ_LEVEL, write_npz

    arrays = {
        "frames": np.arange(2 * 8 * 8 * 3, dtype=np.uint8).reshape(2, 8, 8, 3),
        "K": np.eye(3),
        "meta": np.array('{"backend": "colmap"}'),
        "render_s": np.array(1.5),
    }
    write_npz(tmp_path / "a.npz", **arrays)
    z = np.load(tmp_path / "a.npz", allow_pickle=False)
    assert sorted(z.files) == sorted(arrays)
    assert all(
        np.array_equal(z[k], v) and z[k].dtype == v.dtype and z[k].shape == v.shape
        for k, v in arrays.items()
    )
    with zipfile.ZipFile(tmp_path / "a.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED} and NPZ_LEVEL == 1
    with pytest.raises(ValueError, match="allow_pickle"):
        write_npz(tmp_path / "b.npz", o=np.array([{"a": 1}], dtype=object))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


def test_append_json_grows_a_list_and_refuses_anything_else(tmp_path):
    """append_json (the benchmarks' result files): a missing file becomes a one-entry list, each
    call adds one entry at the end, and a file that is not a JSON list is an InputError naming it,
    left unchanged."""
    from geot2v.io.atomic import append_json, read_json

    path = tmp_path / "sub" / "rows.json"
    append_json(path, {"run": 1})
    append_json(path, {"run": 2})
    assert read_json(path) == [{"run": 1}, {"run": 2}]
    bad = tmp_path / "bad.json"
    bad.write_text('{"run": 0}\n')
    with pytest.raises(InputError, match="bad.json.*not a JSON list"):
        append_json(bad, {"run": 3})
    assert bad.read_text() == '{"run": 0}\n'


def test_results_get_the_users_umask(tmp_path):
    """Atomic writes go through a private temporary file; the result has the mode a plain write
    would."""
    import os

    from geot2v.io.atomic import atomic_dir, write_bytes

    old = os.umask(0o022)
    try:
        write_bytes(tmp_path / "a.txt", b"x")
        with atomic_dir(tmp_path / "d") as d:
            (d / "f").write_text("y")
        os.umask(0o077)
        write_bytes(tmp_path / "b.txt", b"x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755
    assert (tmp_path / "b.txt").stat().st_mode & 0o777 == 0o600


def test_a_write_the_file_system_refuses_names_its_file(tmp_path, monkeypatch, capsys):
    """ENOSPC from a write names no file; the error the user reads names the one being written."""
    import errno
    from pathlib import Path

    from geot2v.io.atomic import write_bytes

    def full(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", full)
    import pytest

    with pytest.raises(OSError) as e:
        write_bytes(tmp_path / "profile.json", b"x")
    assert e.value.filename == str(tmp_path / "profile.json") and e.value.errno == errno.ENOSPC
    assert not list(tmp_path.iterdir())  # no temporary left behind
