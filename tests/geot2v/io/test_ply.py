"""The MedianGS proxy as a standard 3DGS PLY."""

from tests.helpers import fit_clip


def test_ply_is_standard(tmp_path, small_orbit):
    from geot2v.io.ply import read_ply_header, write_ply
    from geot2v.splat.static import collapse

    frames, gt = small_orbit
    fit, _ = fit_clip(frames[:5], gt.select(range(5)))
    write_ply(tmp_path / "g.ply", fit.params, collapse(fit, "median"))
    n, props = read_ply_header(tmp_path / "g.ply")
    assert n == len(fit.params["means"])
    n_rest = 3 * ((fit.config.sh_degree + 1) ** 2 - 1)
    assert props[:6] == ["x", "y", "z", "nx", "ny", "nz"] and props[-1] == "rot_3"
    assert sum(p.startswith("f_rest_") for p in props) == n_rest
