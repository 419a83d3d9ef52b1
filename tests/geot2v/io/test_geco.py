"""GeCo score files: GeCo's layout read into panel columns, bad files refused naming file and
row."""

import pytest

from geot2v.errors import InputError
from geot2v.io.geco import read_geco_csv


def test_reads_gecos_layout_into_panel_columns(tmp_path):
    p = tmp_path / "g.csv"
    p.write_text("clip_id,category,motion,depth,fused\nm/a,indoor,0.1,0.2,0.3\nm/b,outdoor,1,2,3\n")
    g = read_geco_csv(p)
    assert list(g.columns) == [
        "clip_id",
        "geco_category",
        "geco_motion",
        "geco_depth",
        "geco_fused",
    ]
    assert g["geco_fused"].tolist() == [0.3, 3.0] and g["geco_category"].tolist() == [
        "indoor",
        "outdoor",
    ]


@pytest.mark.parametrize(
    "text, problem",
    [
        ("clip_id,category,motion,fused\na,x,1,2\n", "no depth column"),
        (
            "clip_id,category,motion,depth,fused\na,x,1,2,3\na,x,1,2,4\n",
            "'a' appears more than once",
        ),
        (
            "clip_id,category,motion,depth,fused\na,x,1,2,3\nb,x,1,two,4\n",
            r"row 3 \(b\): depth = 'two'",
        ),
        ("clip_id,category,motion,depth,fused\na,x,1,2,\n", "row 2 .*fused"),
        ("clip_id,category,motion,depth,fused\n,x,1,2,3\n", "row 2: empty clip_id"),
        ("", "not a GeCo CSV"),
    ],
)
def test_bad_files_are_refused_naming_file_and_problem(tmp_path, text, problem):
    p = tmp_path / "g.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=problem) as e:
        read_geco_csv(p)
    assert str(p) in str(e.value)
    with pytest.raises(InputError, match="no such GeCo score file"):
        read_geco_csv(tmp_path / "missing.csv")
