"""Figures: the CEMR contact sheet (paper Fig. 3), the A1 trajectory panel, galleries, plots."""

from __future__ import annotations

import cv2
import numpy as np

from geot2v.io.atomic import atomic_path
from geot2v.io.images import flow_to_rgb, grid, heat, label, write_image
from geot2v.metrics import METRICS
from geot2v.records import Trajectory


def pyplot():
    """matplotlib's pyplot on the Agg backend (files only, no display): what every plot here draws
    with."""
    import matplotlib  # heavy

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # heavy

    return plt


def save_figure(fig, path) -> None:
    """Write ``fig`` to ``path`` as a PNG (atomically) and close it."""
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    pyplot().close(fig)


def _tile(img, size=128):
    return cv2.resize(np.ascontiguousarray(img), (size, size), interpolation=cv2.INTER_NEAREST)


def preview_indices(n_frames: int, n_cols: int = 6) -> np.ndarray:
    """The evenly spaced frames a clip's contact sheet and previews show (first and last
    included)."""
    return np.round(np.linspace(0, n_frames - 1, n_cols)).astype(int)


def previews(frames, flexible, median, n_cols: int = 6, size: int = 128) -> dict:
    """The clip's preview frames for reports (``previews.npz`` beside ``profile.json``): the
    :func:`preview_indices` frames of the input, the DeformableGS and the MedianGS renders, resized
    to ``size``² (area filter), uint8; small enough to travel with a panel's results."""
    idx = preview_indices(len(frames), n_cols)
    r = lambda v: np.stack(
        [
            cv2.resize(np.ascontiguousarray(v[i]), (size, size), interpolation=cv2.INTER_AREA)
            for i in idx
        ]
    )
    return {"index": idx, "frames": r(frames), "flexible": r(flexible), "median": r(median)}


def cemr_contact_sheet(
    path, frames, flexible, median, f_orig, f_med, pairs, metrics, n_cols: int = 6, size=128
):
    """Rows: frames / DeformableGS render / MedianGS render / |frame - MedianGS|; then for each
    CEMR pair: input flow, MedianGS-render flow, flow-error heatmap, all on one shared scale."""
    idx = preview_indices(len(frames), n_cols)
    diff = np.abs(frames.astype(np.int16) - median.astype(np.int16)).astype(np.uint8)
    dmax = max(1, int(np.percentile(diff, 99.5)))
    rows = [
        [label(_tile(frames[i], size), f"frame {i}") for i in idx],
        [label(_tile(flexible[i], size), f"DefGS {i}") for i in idx],
        [label(_tile(median[i], size), f"MedianGS {i}") for i in idx],
        [label(_tile(heat(diff[i].mean(-1), dmax), size), f"|diff| {i}") for i in idx],
    ]
    mags = [np.linalg.norm(f, axis=-1) for f in list(f_orig) + list(f_med)]
    vmax = max(1e-3, float(np.percentile(np.concatenate([m.ravel() for m in mags]), 99)))
    frow = []
    for k, (a, b) in enumerate(zip(f_orig, f_med)):
        err = np.linalg.norm(a - b, axis=-1)
        i = pairs[k]
        frow += [
            label(_tile(flow_to_rgb(a, vmax), size), f"in flow {i}"),
            label(_tile(flow_to_rgb(b, vmax), size), f"render flow {i}"),
            label(_tile(heat(err, vmax), size), f"flow err {i}"),
        ]
    rows.append(frow[:n_cols] if len(frow) > n_cols else frow)
    if len(frow) > n_cols:
        rows.append(frow[n_cols:])
    txt = (
        f"flow {metrics.get('flow', float('nan')):.3f} "
        f" E_med {metrics.get('e_med', float('nan')):.4f}  "
        f"E_fit {metrics.get('e_fit', float('nan')):.4f} "
        f" CEMR {metrics.get('cemr', float('nan')):.3f}  "
        f"gap {metrics.get('sf_gap', float('nan')):.4f}  (shared flow scale {vmax:.2f} px)"
    )
    img = grid(rows)
    banner = np.full((22, img.shape[1], 3), 255, np.uint8)
    cv2.putText(banner, txt, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    write_image(path, np.concatenate([banner, img], 0))


def _trajectory_row(fig, gs, traj: Trajectory, frames: np.ndarray | None, title: str = "") -> None:
    """One A1 row in the four cells of ``gs``: PCA of raw/smoothed centres (first green, last red),
    per-frame horizontal FOV, 10-point cumulative turn with the one-revolution line, sampled
    frames."""
    ax = fig.add_subplot(gs[0])
    if traj.ok:
        cs = np.asarray(traj.centers_smooth)
        cr = np.asarray(traj.centers_norm)
        mu = cs.mean(0)
        _, _, Vt = np.linalg.svd(cs - mu)
        P = Vt[:2].T
        pr, ps = (cr - mu) @ P, (cs - mu) @ P
        ax.plot(pr[:, 0], pr[:, 1], color="0.6", lw=1, label="raw")
        ax.plot(ps[:, 0], ps[:, 1], color="tab:blue", lw=2, label="smoothed")
        ax.scatter(*ps[0], color="tab:green", zorder=3)
        ax.scatter(*ps[-1], color="tab:red", zorder=3)
        ax.legend(fontsize=7)
    else:
        ax.text(
            0.5,
            0.5,
            "failed camera\n" + traj.reason,
            ha="center",
            va="center",
            fontsize=8,
            wrap=True,
        )
    ax.set_title("centres (PCA, relative)", fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    ax = fig.add_subplot(gs[1])
    hf = np.asarray(traj.hfov_deg or [], float)
    if hf.size:
        ax.plot(hf, color="tab:purple")
    ax.set_title("horizontal FOV (deg)", fontsize=9)
    ax.set_xlabel("frame", fontsize=8)
    ax = fig.add_subplot(gs[2])
    if traj.ok:
        arc = np.asarray(traj.arc_points)
        d = np.diff(arc, axis=0)
        u = d / np.linalg.norm(d, axis=1, keepdims=True)
        ang = np.degrees(np.arccos(np.clip((u[1:] * u[:-1]).sum(1), -1, 1)))
        ax.plot(np.arange(1, len(ang) + 1), np.cumsum(ang), marker="o", color="tab:orange")
    ax.axhline(360, color="k", ls="--", lw=1)
    ax.set_title(f"cumulative turn {traj.turn_deg:.0f} deg", fontsize=9)
    ax = fig.add_subplot(gs[3])
    if frames is not None and len(frames):
        idx = np.round(np.linspace(0, len(frames) - 1, min(7, len(frames)))).astype(int)
        ax.imshow(np.concatenate([_tile(frames[i], 96) for i in idx], 1))
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=9)


def trajectory_figure(path, traj: Trajectory, frames: np.ndarray | None = None, title: str = ""):
    """The A1 panel of one clip (:func:`_trajectory_row`), ``frames`` sampled evenly (at most
    seven)."""
    trajectory_composite(path, [(title, traj, frames)])


def trajectory_composite(path, cases: list, suptitle: str = ""):
    """The composite A1 figure: one :func:`_trajectory_row` per case ``(title, trajectory,
    frames)``."""
    plt = pyplot()
    fig = plt.figure(figsize=(13, 3.2 * len(cases)))
    gs = fig.add_gridspec(len(cases), 4, width_ratios=[1, 1, 1, 2.2])
    for i, (title, traj, frames) in enumerate(cases):
        _trajectory_row(
            fig, [gs[i, j] for j in range(4)], traj, frames, title if len(cases) > 1 else ""
        )
    fig.suptitle(suptitle or (cases[0][0] if len(cases) == 1 else ""), fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def metric_by_group(df, metric: str, by: str, path):
    """Strip plot of one metric per group (model, family) with the group medians; the metric
    metadata supplies the label and the better-direction arrow."""
    import pandas as pd  # heavy

    plt = pyplot()
    groups = sorted(df[by].astype(str).unique())
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(groups)), 3.2))
    for i, g in enumerate(groups):
        d = pd.to_numeric(df[df[by].astype(str) == g][metric], errors="coerce").dropna().values
        ax.scatter(i + np.random.default_rng(i).uniform(-0.15, 0.15, len(d)), d, s=10, alpha=0.7)
        if len(d):
            ax.hlines(np.median(d), i - 0.3, i + 0.3, color="k")
    counts = [
        int(pd.to_numeric(df[df[by].astype(str) == g][metric], errors="coerce").notna().sum())
        for g in groups
    ]
    # a median line over one point is that point: n says so
    ax.set_xticks(
        range(len(groups)),
        [f"{g} (n={n})" for g, n in zip(groups, counts)],
        rotation=30,
        ha="right",
        fontsize=7,
    )
    m = METRICS.get(metric)
    ax.set_title(f"{m.label if m else metric} {m.arrow if m else ''} by {by}", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def scatter_by_group(path, panels, groups, diagonal: bool = False) -> None:
    """A row of scatter plots, one per ``(x, y, xlabel, ylabel)`` of ``panels`` (aligned pandas
    Series), the points coloured by ``groups`` (a Series of labels, ``""`` for none); ``diagonal``
    draws y = x."""
    import pandas as pd  # heavy

    plt = pyplot()
    labels = [g for g in dict.fromkeys(groups.astype(str)) if g]
    colours = dict(zip(labels, plt.get_cmap("tab10").colors))
    fig, axs = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.4), squeeze=False)
    for ax, (x, y, xl, yl) in zip(axs[0], panels):
        x, y = pd.to_numeric(x, errors="coerce"), pd.to_numeric(y, errors="coerce")
        for g in [""] + labels:
            sel = (groups.astype(str) == g) & x.notna() & y.notna()
            ax.scatter(x[sel], y[sel], s=12, color=colours.get(g, "0.6"), label=g or "no stratum")
        if diagonal and (x.notna() & y.notna()).any():
            lo, hi = float(min(x.min(), y.min())), float(max(x.max(), y.max()))
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_xlabel(xl, fontsize=8)
        ax.set_ylabel(yl, fontsize=8)
    axs[0][-1].legend(fontsize=6, loc="best")
    fig.tight_layout()
    save_figure(fig, path)
