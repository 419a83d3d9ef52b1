"""The offline camera backend: COLMAP through pycolmap, tuned for short generated videos.

Recipe (measured on real clips; see docs/DESIGN.md and issue notes):

1. SIFT features on the fair-format frames, one shared SIMPLE_PINHOLE camera whose focal
   length is a prior from an assumed horizontal FOV (default 60 deg), principal point centred;
2. sequential matching with a wide linear overlap (20; pycolmap's ``quadratic_overlap`` is
   turned off because it pairs only frames 1, 2, 4, 8, ... apart), or exhaustive matching;
3. global mapping (``pycolmap.global_mapping``) with the focal length held fixed (incremental
   mapping as the configurable alternative);
4. a final bundle adjustment that refines the focal length only when the refined value stays
   plausible (within ``focal_ratio_bounds`` of the prior) and does not worsen reprojection;
5. a posed frame thrown off the path of its temporal neighbours (``path_outliers``: a
   misregistration of the global mapper, which bundle adjustment keeps) is unposed again and listed
   in the evidence;
   frames left unregistered are registered late by absolute pose estimation against the model
   (2D-3D correspondences through their verified matches), else filled by a documented, flagged
   rule: slerp/lerp between the nearest posed neighbours (``interpolated``), or the nearest
   pose at the ends (``held``). Nothing is filled silently: ``frame_status`` says what happened;
6. the model is re-expressed in VGGT's output convention (world = first posed camera, median
   point distance 1; ``world_frame``), since the fit's A6 settings assume that scene scale.

Deterministic: one thread, fixed seeds. A failed reconstruction is a record with every frame
``unposed`` and the reason in ``provenance['error']``, never an exception.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from geot2v._pycolmap import log_into, pycolmap
from geot2v.camera import subsample_points
from geot2v.errors import SpecError
from geot2v.geometry import camera_centers, focal_from_fov, to_reference_frame
from geot2v.records import Cameras

log = logging.getLogger(__name__)


@contextlib.contextmanager
def _phase(clock: dict, name: str):
    """Add the block's wall time to ``clock[name]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        clock[name] = clock.get(name, 0.0) + time.perf_counter() - t0


def is_static(frames: np.ndarray, tolerance: float = 1.0) -> bool:
    """Whether no frame's mean absolute grey difference from the first exceeds ``tolerance``
    (0-255).

    >>> f = np.full((3, 8, 8, 3), 100, np.uint8)
    >>> is_static(f), is_static(np.concatenate([f, f[:1] + 9]))
    (True, False)
    """
    grey = lambda f: f.astype(np.float32).mean(-1)
    g0 = grey(frames[0])
    # frame by frame, the last first: a moving clip is told by one or two frames
    return not any(np.abs(grey(f) - g0).mean() > tolerance for f in frames[:0:-1])


def static_cameras(frames: np.ndarray, focal: float, provenance: dict, grid: int = 64) -> Cameras:
    """The cameras of a clip whose images do not change: one pose (the identity) for every frame,
    the prior focal length. Posed but not registered (nothing was matched), confidence 0 (it is a
    prior). One view fixes no depth, so the points are the first frame's pixels (a ``grid`` x
    ``grid`` lattice) on the plane at depth 1, the scale the offline backend gives every scene: any
    depth explains a single view, and a feed-forward backend (VGGT) would likewise return a depth
    map for it.

    >>> c = static_cameras(np.zeros((3, 8, 8, 3), np.uint8), 7.0, {}, grid=4)
    >>> c.points.shape, float(c.points[:, 2].min()), c.frame_status[0]
    ((16, 3), 1.0, 'static')
    """
    T_, h, w = frames.shape[:3]
    K = np.repeat(np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1.0]])[None], T_, 0)
    T = np.repeat(np.concatenate([np.eye(3), np.zeros((3, 1))], 1)[None], T_, 0)
    ys, xs = np.meshgrid(
        (np.arange(min(grid, h)) + 0.5) * h / min(grid, h),
        (np.arange(min(grid, w)) + 0.5) * w / min(grid, w),
        indexing="ij",
    )
    pts = np.stack([(xs - w / 2) / focal, (ys - h / 2) / focal, np.ones_like(xs)], -1).reshape(
        -1, 3
    )
    cols = frames[0][ys.astype(int).ravel(), xs.astype(int).ravel()]
    return Cameras(
        K=K,
        T_w2c=T,
        frame_status=["static"] * T_,
        points=pts.astype(np.float32),
        colors=cols.astype(np.uint8),
        backend="colmap",
        provenance=provenance
        | {
            "note": "no image motion: a fixed camera and the first frame on the plane "
            "at depth 1 (no COLMAP run)"
        },
        evidence={"camera_confidence": 0.0, "frac_registered": 0.0, "static": True},
    )


@dataclass(frozen=True)
class ColmapConfig:
    """Settings of the offline COLMAP backend (A6's FOV prior, matching, mapping, filling,
    confidence)."""

    mapper: str = "global"  # global | incremental
    matching: str = "sequential"  # sequential | exhaustive
    overlap: int = 20
    loop_detection: bool = False
    fov_prior_deg: float = 60.0
    refine_focal: bool = True  # in the final BA, accepted only when plausible
    # after the final BA, COLMAP's point filter with its incremental mapper's defaults: a bundle
    # adjustment of an inconsistent (generated) clip can send points to ~10^13 units with rays
    # meeting at 0 degrees, and a Gaussian started there feeds that raw position to the deformation
    # MLP
    filter_max_reproj_error: float = 4.0  # pixels
    filter_min_tri_angle: float = 1.5  # degrees
    focal_ratio_bounds: tuple = (0.5, 2.0)
    camera_mode: str = "single"  # single | per_frame
    max_num_features: int = 8192
    # SIFT's first octave: -1 (COLMAP's default) detects on the frames upsampled twice, 0 on the
    # frames as they are. Measured on the calibration split's posed runs at 256^2 (bird x6, juice):
    # 0 makes the backend 2.2-2.6x faster but its relative-rotation error 1.0-1.8x larger (bird
    # 0.49-0.97 -> 0.68-1.41 deg, juice 0.07 -> 0.29 deg, juice's centre error 0.2 -> 3.8 % of the
    # path): kept at -1 (benchmarks/RESULTS.md)
    first_octave: int = -1
    register_late: bool = True
    # one or two posed frames whose camera centres lie this many median steps off the path where it
    # goes on (``path_outliers``) are a misregistration (the global mapper places a weakly connected
    # frame far off and bundle adjustment keeps it there): they are unposed again, then filled. The
    # calibration split's clips whose estimated path follows the ground truth reach 3.5 at most;
    # misplaced frames seen on other clips 20 to 10^5 (0 turns the check off)
    outlier_steps: float = 10.0
    fill: str = "interpolate"  # interpolate | none
    max_points: int = 120_000
    # "first_camera": the model re-expressed as VGGT returns its output (world = first posed camera,
    # median point distance 1), so the DeformableGS settings of A6 (fixed spatial lr scale 5, no
    # scene normalisation) meet the scene scale they meet in the paper; "colmap": COLMAP's own
    # arbitrary frame (measured: a generated clip's points at ~10^4 units)
    world_frame: str = "first_camera"
    seed: int = 0
    num_threads: int = 1
    # frames that differ from the first by at most this mean grey level (0-255; codec noise is ~0.5)
    # show no motion at all: their camera did not move, which COLMAP cannot say (it finds no
    # two-view geometry without parallax), so every frame gets the first camera's pose and the prior
    # focal, status "static"
    static_tolerance: float = 1.0

    def __post_init__(self):
        for f, allowed in (
            ("mapper", ("global", "incremental")),
            ("matching", ("sequential", "exhaustive")),
            ("camera_mode", ("single", "per_frame")),
            ("fill", ("interpolate", "none")),
            ("world_frame", ("first_camera", "colmap")),
        ):
            if getattr(self, f) not in allowed:
                raise SpecError(
                    f"colmap.{f}", f"must be one of {allowed}, got {getattr(self, f)!r}"
                )
        for f in ("filter_max_reproj_error", "filter_min_tri_angle", "outlier_steps"):
            if not getattr(self, f) >= 0:
                raise SpecError(f"colmap.{f}", f"must be >= 0, got {getattr(self, f)}")
        if not 10 <= self.fov_prior_deg <= 150:
            raise SpecError(
                "colmap.fov_prior_deg", f"must be in [10, 150], got {self.fov_prior_deg}"
            )


def confidence(
    frac_registered: float,
    reproj: float,
    focal_ratio: float,
    n_points: int,
    track: float,
    bounds=(0.5, 2.0),
) -> tuple[float, dict]:
    """``camera_confidence`` in [0, 1]: the product of five factors, each 1 when healthy.

    * registered fraction (frames posed by SfM itself, not filled);
    * reprojection: 1 at <= 1 px mean error, falling linearly to 0 at 3 px;
    * focal plausibility: 1 inside ``bounds`` x the FOV prior, else 0.25;
    * structure: min(1, points / 300);
    * tracks: min(1, (mean track length - 2) / 2), i.e. 1 from length 4 on.
    Clips below 0.5 are reported as untrustworthy cameras ("failed camera diagnostic").
    """
    f = {
        "registered": float(frac_registered),
        "reprojection": float(np.clip(1 - (reproj - 1.0) / 2.0, 0, 1))
        if np.isfinite(reproj)
        else 0.0,
        "focal": 1.0 if bounds[0] <= focal_ratio <= bounds[1] else 0.25,
        "structure": float(min(1.0, n_points / 300.0)),
        "tracks": float(np.clip((track - 2.0) / 2.0, 0, 1)) if np.isfinite(track) else 0.0,
    }
    return float(np.prod(list(f.values()))), f


def path_outliers(T: np.ndarray, status: list, steps: float, longest: int = 2) -> list[int]:
    """Posed frames thrown off the camera path: runs of at most ``longest`` consecutive posed
    frames, each farther than ``steps`` median steps (between consecutive posed frames) from the
    midpoint of the posed frames around the run and more than twice as far as those two lie apart
    (the path goes on near where it left off: an excursion a continuous video cannot make, not a
    jump of the whole path after it). At the clip's ends a frame is compared with the two posed
    frames next to it.

    >>> T = np.repeat(np.eye(3, 4)[None], 9, 0)
    >>> T[:, 0, 3] = -np.arange(9.0)  # a straight path, unit steps
    >>> T[4, 1, 3] = -50.0  # one centre thrown 50 steps off it
    >>> path_outliers(T, ["registered"] * 9, steps=10.0)
    [4]
    >>> path_outliers(T, ["registered"] * 4 + ["unposed"] + ["registered"] * 4, steps=10.0)
    []
    >>> T[5:, 1, 3] = -50.0  # the path continues from there: a jump, no excursion
    >>> path_outliers(T, ["registered"] * 9, steps=10.0)
    []
    """
    posed = [i for i, s in enumerate(status) if s in ("registered", "registered_late")]
    if steps <= 0 or len(posed) < 3:
        return []
    C = camera_centers(T[posed])
    step = float(np.median(np.linalg.norm(np.diff(C, axis=0), axis=1)))
    if step <= 0:
        return []
    n, far, out = len(C), steps * step, set()
    for L in range(1, longest + 1):
        for k in range(1, n - L):  # the run k .. k+L-1 between k-1 and k+L
            a, b = C[k - 1], C[k + L]
            least = max(far, 2 * np.linalg.norm(a - b))
            if all(np.linalg.norm(C[k + j] - (a + b) / 2) > least for j in range(L)):
                out.update(range(k, k + L))
    for k, (a, b) in ((0, (1, 2)), (n - 1, (n - 2, n - 3))):  # the ends
        if np.linalg.norm(C[k] - C[a]) > max(far, 2 * np.linalg.norm(C[a] - C[b])):
            out.add(k)
    return sorted(posed[k] for k in out)


def fill_missing(T: np.ndarray, status: list) -> tuple[np.ndarray, list]:
    """Slerp/lerp unposed frames between posed neighbours; hold the nearest pose at the ends."""
    posed = [i for i, s in enumerate(status) if s != "unposed"]
    if len(posed) < 2:
        return T, status
    T = T.copy()
    status = list(status)
    R = Rotation.from_matrix(T[posed, :, :3])
    C = np.stack([-T[i, :, :3].T @ T[i, :, 3] for i in posed])
    slerp = Slerp(posed, R)
    for i, s in enumerate(status):
        if s != "unposed":
            continue
        if posed[0] < i < posed[-1]:
            Ri = slerp([i]).as_matrix()[0]
            j = np.searchsorted(posed, i)
            a, b = posed[j - 1], posed[j]
            ci = C[j - 1] + (C[j] - C[j - 1]) * (i - a) / (b - a)
            status[i] = "interpolated"
        else:
            k = 0 if i < posed[0] else -1
            Ri, ci = R[k].as_matrix(), C[k]
            status[i] = "held"
        T[i] = np.concatenate([Ri, (-Ri @ ci)[:, None]], 1)
    return T, status


class ColmapCameras:
    """Offline cameras: pycolmap features, matching and global (or incremental) mapping with a FOV
    prior."""

    name = "colmap"

    def __init__(self, **kw):
        self.cfg = ColmapConfig(**kw)

    def config(self) -> dict:
        """The backend's settings as a dict (cache key, provenance)."""
        return asdict(self.cfg)

    @property
    def version(self) -> str:
        """pycolmap's version and this backend's, recorded with every estimate."""
        return f"pycolmap-{pycolmap.__version__}"

    # ------------------------------------------------------------------ pipeline pieces
    def _options(self, f0: float, w: int, h: int):
        c = self.cfg
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_PINHOLE"
        reader.camera_params = f"{f0},{w / 2},{h / 2}"
        ext = pycolmap.FeatureExtractionOptions()
        ext.num_threads = c.num_threads
        ext.use_gpu = False
        ext.sift.max_num_features = c.max_num_features
        ext.sift.first_octave = c.first_octave
        match = pycolmap.FeatureMatchingOptions()
        match.num_threads = c.num_threads
        match.use_gpu = False
        return reader, ext, match

    def _map(self, db: Path, img_dir: Path, out: Path):
        c = self.cfg
        if c.mapper == "global":
            o = pycolmap.GlobalPipelineOptions()
            o.num_threads = c.num_threads
            o.random_seed = c.seed
            o.mapper.num_threads = c.num_threads
            o.mapper.random_seed = c.seed
            ba = o.mapper.bundle_adjustment
            ba.refine_focal_length = False
            ba.refine_principal_point = False
            ba.refine_extra_params = False
            ba.ceres.use_gpu = False
            ba.ceres.solver_options.num_threads = c.num_threads
            return pycolmap.global_mapping(str(db), str(img_dir), str(out), o)
        o = pycolmap.IncrementalPipelineOptions()
        o.num_threads = c.num_threads
        o.random_seed = c.seed
        o.ba_refine_focal_length = False
        o.ba_refine_extra_params = False
        o.ba_use_gpu = False
        return pycolmap.incremental_mapping(str(db), str(img_dir), str(out), o)

    def _final_ba(self, rec, f0: float) -> dict:
        """Bundle adjustment; the focal is refined only if it stays plausible."""
        info = {"focal_prior": f0}
        before = rec.compute_mean_reprojection_error()

        def run(refine: bool):
            o = pycolmap.BundleAdjustmentOptions()
            o.refine_focal_length = refine
            o.refine_principal_point = False
            o.refine_extra_params = False
            o.ceres.use_gpu = False
            o.ceres.solver_options.num_threads = self.cfg.num_threads
            pycolmap.bundle_adjustment(rec, o)

        if self.cfg.refine_focal:
            snapshot = pycolmap.Reconstruction(rec)
            run(True)
            fs = [cam.focal_length for cam in rec.cameras.values()]
            ratio = float(np.median(fs)) / f0
            lo, hi = self.cfg.focal_ratio_bounds
            err = rec.compute_mean_reprojection_error()
            # robust-loss BA may nudge the mean
            if lo <= ratio <= hi and err <= 1.05 * before + 1e-9:
                info.update(focal_refined=True, focal_ratio=ratio)
                return info | {"reproj_before": before, "reproj_after": err}
            info.update(focal_refined=False, focal_rejected_ratio=ratio)
            return info | {"restore": snapshot, "reproj_before": before}
        run(False)
        return info | {
            "focal_refined": False,
            "reproj_before": before,
            "reproj_after": rec.compute_mean_reprojection_error(),
        }

    def _filter_points(self, rec) -> int:
        """COLMAP's filter of the points after a bundle adjustment: those with an observation
        reprojected further than ``filter_max_reproj_error`` px, behind a camera, or whose rays meet
        at less than ``filter_min_tri_angle`` degrees lose it (a point left with fewer than two
        goes). Returns the number of points removed."""
        before = rec.num_points3D()
        pycolmap.ObservationManager(rec).filter_all_points3D(
            self.cfg.filter_max_reproj_error, self.cfg.filter_min_tri_angle
        )
        return before - rec.num_points3D()

    def _register_late(self, rec, db: Path, names: list[str], missing: list[int]) -> list[int]:
        """Absolute pose for unregistered frames from their matches to registered frames."""
        done = []
        database = (
            pycolmap.Database.open(str(db))
            if hasattr(pycolmap.Database, "open")
            else pycolmap.Database(str(db))
        )
        try:
            by_name = {
                database.read_image_with_name(n).name: database.read_image_with_name(n)
                for n in names
            }
            reg = {im.name: im for im in rec.images.values() if im.has_pose}
            cam = next(iter(rec.cameras.values()))
            for i in missing:
                q = by_name[names[i]]
                kq = database.read_keypoints(q.image_id)[:, :2]
                p2, p3, seen = [], [], set()
                for rn, rim in reg.items():
                    rid_db = by_name[rn].image_id
                    try:
                        tvg = database.read_two_view_geometry(q.image_id, rid_db)
                        m = np.asarray(tvg.inlier_matches)
                    except Exception:
                        continue
                    if m.size == 0:
                        continue
                    # the database answers in the order asked: column 0 indexes q's keypoints
                    for a, b in m:
                        p2d = rim.points2D[int(b)]
                        if p2d.has_point3D() and int(a) not in seen:
                            seen.add(int(a))
                            p2.append(kq[int(a)])
                            p3.append(rec.points3D[p2d.point3D_id].xyz)
                if len(p2) < 12:
                    continue
                est = pycolmap.estimate_and_refine_absolute_pose(
                    np.array(p2, np.float64), np.array(p3, np.float64), cam
                )
                if est is None or est.get("num_inliers", 0) < 12:
                    continue
                done.append((i, np.array(est["cam_from_world"].matrix())))
        finally:
            database.close()
        return done

    # ------------------------------------------------------------------------ estimate
    def estimate(self, frames: np.ndarray, workdir, gt=None) -> Cameras:
        """Cameras of ``frames`` (T,H,W,3 uint8): features, matching and mapping in ``workdir``
        (emptied first), the largest model's poses, late registration and filling of the frames it
        left, the scene re-expressed in the reference frame, and the evidence behind
        ``camera_confidence``. A clip whose images do not change gets :func:`static_cameras`."""
        c = self.cfg
        prov = {"backend": "colmap", "version": self.version, "config": self.config()}
        if is_static(frames, c.static_tolerance):
            return static_cameras(frames, focal_from_fov(c.fov_prior_deg, frames.shape[2]), prov)
        T_, h, w = frames.shape[:3]
        f0 = focal_from_fov(c.fov_prior_deg, w)
        K = np.repeat(np.array([[f0, 0, w / 2], [0, f0, h / 2], [0, 0, 1.0]])[None], T_, 0)
        T = np.full((T_, 3, 4), np.nan)
        status = ["unposed"] * T_
        empty = lambda err: Cameras(
            K=K,
            T_w2c=T,
            frame_status=status,
            points=np.zeros((0, 3), np.float32),
            colors=np.zeros((0, 3), np.uint8),
            backend="colmap",
            provenance=prov | {"error": err},
            evidence={"camera_confidence": 0.0, "frac_registered": 0.0},
        )
        clock = prov["timings"] = {}  # seconds of each phase (where the cameras stage's time goes)
        try:
            recs, db, names = self._reconstruct(frames, Path(workdir), f0, clock)
        except Exception as e:  # pycolmap raises RuntimeError/ValueError on degenerate input
            log.warning("COLMAP failed: %s", e)
            return empty(f"{type(e).__name__}: {e}")
        if not recs:
            return empty("no reconstruction: too few verified matches or no valid initial pair")
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        with _phase(clock, "bundle_adjustment_s"):
            ba = self._final_ba(rec, f0)
            if "restore" in ba:
                rec = ba.pop("restore")
                self._bundle_adjust_fixed_intrinsics(rec)
                ba["reproj_after"] = rec.compute_mean_reprojection_error()
            ba["points_filtered"] = self._filter_points(rec)
        with _phase(clock, "register_late_s"):
            n_sfm = self._poses(rec, db, names, K, T, status, prov)
        outliers = path_outliers(T, status, c.outlier_steps)
        for i in outliers:
            n_sfm -= status[i] == "registered"
            T[i], status[i] = np.nan, "unposed"
        if c.fill == "interpolate":
            Kref = K[[i for i, s in enumerate(status) if s != "unposed"]]
            T, status = fill_missing(T, status)
            if len(Kref):
                for i, s in enumerate(status):
                    if s in ("interpolated", "held"):
                        K[i] = Kref[0]
        pts = np.array([p.xyz for p in rec.points3D.values()], np.float32).reshape(-1, 3)
        cols = np.array([p.color for p in rec.points3D.values()], np.uint8).reshape(-1, 3)
        pts, cols = subsample_points(pts, cols, c.max_points, c.seed)
        if c.world_frame == "first_camera" and n_sfm:
            ref = next(i for i, s in enumerate(status) if s != "unposed")
            T, pts, scale = to_reference_frame(T, pts, ref)
            prov["world_frame"] = {
                "rule": "first posed camera, median point distance 1",
                "frame": ref,
                "scale": scale,
            }
        evidence = self._evidence(rec, K, status, n_sfm, f0, len(pts)) | {
            "n_models": len(recs),
            "bundle_adjustment": ba,
            "path_outliers": outliers,
        }
        return Cameras(
            K=K,
            T_w2c=T,
            frame_status=status,
            points=pts,
            colors=cols,
            backend="colmap",
            provenance=prov,
            evidence=evidence,
        )

    def _reconstruct(self, frames: np.ndarray, workdir: Path, f0: float, clock: dict | None = None):
        """Features, matches and mapping of ``frames`` in ``workdir``: (models, database path, image
        names); the seconds of each phase go to ``clock``."""
        clock = {} if clock is None else clock
        c = self.cfg
        if workdir.exists():
            shutil.rmtree(workdir)
        img_dir = workdir / "images"
        img_dir.mkdir(parents=True)
        log_into(workdir / "log")
        h, w = frames.shape[1:3]
        names = [f"{i:03d}.png" for i in range(len(frames))]
        for n, f in zip(names, frames):
            # uncompressed (lossless either way): COLMAP reads the same pixels, sooner
            cv2.imwrite(
                str(img_dir / n),
                np.ascontiguousarray(f[:, :, ::-1]),
                [cv2.IMWRITE_PNG_COMPRESSION, 0],
            )
        db = workdir / "database.db"
        pycolmap.set_random_seed(c.seed)
        reader, ext, match = self._options(f0, w, h)
        mode = (
            pycolmap.CameraMode.SINGLE
            if c.camera_mode == "single"
            else pycolmap.CameraMode.PER_IMAGE
        )
        with _phase(clock, "extraction_s"):
            pycolmap.extract_features(
                str(db),
                str(img_dir),
                camera_mode=mode,
                reader_options=reader,
                extraction_options=ext,
                device=pycolmap.Device.cpu,
            )
        with _phase(clock, "matching_s"):
            if c.matching == "sequential":
                pair = pycolmap.SequentialPairingOptions()
                pair.overlap = c.overlap
                pair.quadratic_overlap = False
                pair.loop_detection = c.loop_detection
                pycolmap.match_sequential(
                    str(db),
                    matching_options=match,
                    pairing_options=pair,
                    device=pycolmap.Device.cpu,
                )
            else:
                pycolmap.match_exhaustive(
                    str(db), matching_options=match, device=pycolmap.Device.cpu
                )
        with _phase(clock, "mapping_s"):
            models = self._map(db, img_dir, workdir / "sparse")
        return models, db, names

    def _bundle_adjust_fixed_intrinsics(self, rec) -> None:
        """A bundle adjustment of ``rec`` that keeps its focal lengths and principal points."""
        o = pycolmap.BundleAdjustmentOptions()
        o.refine_focal_length = False
        o.refine_principal_point = False
        o.ceres.use_gpu = False
        o.ceres.solver_options.num_threads = self.cfg.num_threads
        pycolmap.bundle_adjustment(rec, o)

    def _poses(self, rec, db, names: list[str], K, T, status: list, prov: dict) -> int:
        """Fill ``K``, ``T`` and ``status`` in place from ``rec``'s registered images, then register
        the frames it left by absolute pose where it can; returns how many the mapper itself
        registered."""
        by_name = {im.name: im for im in rec.images.values()}
        for i, n in enumerate(names):
            im = by_name.get(n)
            if im is not None and im.has_pose:
                K[i] = rec.cameras[im.camera_id].calibration_matrix()
                T[i] = im.cam_from_world().matrix()
                status[i] = "registered"
        n_sfm = sum(s == "registered" for s in status)
        missing = [i for i, s in enumerate(status) if s == "unposed"]
        if missing and self.cfg.register_late and n_sfm >= 2:
            try:
                for i, M in self._register_late(rec, db, names, missing):
                    T[i] = M
                    K[i] = K[next(j for j, s in enumerate(status) if s == "registered")]
                    status[i] = "registered_late"
            except Exception as e:
                prov["register_late_error"] = f"{type(e).__name__}: {e}"
        return n_sfm

    def _evidence(self, rec, K, status: list, n_sfm: int, f0: float, n_points: int) -> dict:
        """The numbers behind the camera confidence: registration, reprojection, focal ratio,
        structure, tracks."""
        T_ = len(status)
        reproj = (
            float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan")
        )
        track = float(rec.compute_mean_track_length()) if rec.num_points3D() else float("nan")
        fr = (
            float(np.median(K[[i for i, s in enumerate(status) if s != "unposed"], 0, 0]) / f0)
            if n_sfm
            else float("nan")
        )
        frac_reg = sum(s in ("registered", "registered_late") for s in status) / T_
        conf, factors = confidence(
            frac_reg, reproj, fr, n_points, track, self.cfg.focal_ratio_bounds
        )
        return {
            "frac_registered": frac_reg,
            "frac_sfm": n_sfm / T_,
            "frac_posed": sum(s != "unposed" for s in status) / T_,
            "reprojection_error": reproj,
            "mean_track_length": track,
            "n_points": int(n_points),
            "focal_ratio": fr,
            "camera_confidence": conf,
            "confidence_factors": factors,
        }
