"""Manifest rows a panel cannot use are rejected one by one, or the file refused, never a stopped panel."""

import pytest

from geot2v.errors import InputError
from geot2v.panel.manifest import read_manifest


def test_a_long_id_is_one_rejected_row(tmp_path):
    man = tmp_path / "m.csv"
    man.write_text(f"clip_id,path\n{'x' * 300},/a.mp4\nok,/b.mp4\n")
    good, bad = read_manifest(man)
    assert [r["clip_id"] for r in good] == ["ok"] and "longer than 200 bytes" in bad[0]["reason"]


def test_an_unclosed_quote_is_refused_naming_its_row(tmp_path):
    man = tmp_path / "m.csv"
    man.write_text('clip_id,path\na,"/a.mp4\nb,/b.mp4\nc,/c.mp4\n')
    with pytest.raises(InputError, match="row 2 has a field running over several lines"):
        read_manifest(man)
