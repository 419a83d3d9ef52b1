"""Manifest rows a panel cannot use are rejected one by one, or the file refused, never a stopped
panel."""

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


def test_a_prompts_table_without_its_columns_is_one_line_naming_them(tmp_path):
    from geot2v.panel.manifest import manifest_from_layout

    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "a_0.mp4").write_bytes(b"")
    (tmp_path / "p.tsv").write_text("clip\tprompt\nx\ty\n")
    with pytest.raises(
        InputError, match="needs the tab-separated columns path and prompt; it lacks path"
    ):
        manifest_from_layout(tmp_path, prompts_tsv=tmp_path / "p.tsv")


def test_a_manifest_keeps_the_paths_the_user_gave(tmp_path):
    """A clip reached through a link is listed by its path under the root, not by the link's
    target."""
    import os

    from geot2v.panel.manifest import manifest_from_layout

    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "clip.mp4").write_bytes(b"x")
    (tmp_path / "root" / "m").mkdir(parents=True)
    os.symlink(tmp_path / "store" / "clip.mp4", tmp_path / "root" / "m" / "p1_0.mp4")
    rows = manifest_from_layout(tmp_path / "root")
    assert [r["path"] for r in rows] == [str(tmp_path / "root" / "m" / "p1_0.mp4")]
