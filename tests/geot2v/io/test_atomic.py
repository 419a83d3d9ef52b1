"""Atomic writes and the standard files they produce."""


import numpy as np
import pytest

from geot2v.errors import InputError


def test_write_npz_is_a_standard_npz_written_whole_or_not_at_all(tmp_path):
    """write_npz: np.load reads back every array with its dtype and shape (JSON strings and 0-d values
    included), the members are deflated at NPZ_LEVEL, and an array that would need pickling is refused
    without leaving a file behind."""
    import zipfile

    from geot2v.io.atomic import NPZ_LEVEL, write_npz

    arrays = {"frames": np.arange(2 * 8 * 8 * 3, dtype=np.uint8).reshape(2, 8, 8, 3), "K": np.eye(3),
              "meta": np.array('{"backend": "colmap"}'), "render_s": np.array(1.5)}
    write_npz(tmp_path / "a.npz", **arrays)
    z = np.load(tmp_path / "a.npz", allow_pickle=False)
    assert sorted(z.files) == sorted(arrays)
    assert all(np.array_equal(z[k], v) and z[k].dtype == v.dtype and z[k].shape == v.shape for k, v in arrays.items())
    with zipfile.ZipFile(tmp_path / "a.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED} and NPZ_LEVEL == 1
    with pytest.raises(ValueError, match="allow_pickle"):
        write_npz(tmp_path / "b.npz", o=np.array([{"a": 1}], dtype=object))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


def test_append_json_grows_a_list_and_refuses_anything_else(tmp_path):
    """append_json (the benchmarks' result files): a missing file becomes a one-entry list, each call adds
    one entry at the end, and a file that is not a JSON list is an InputError naming it, left unchanged."""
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
