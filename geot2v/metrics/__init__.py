"""Metric metadata: registered once, drives table columns, arrows and sort order in reports."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MetricInfo:
    """How a metric is labelled, which way is better, its units, meaning and paper section."""

    key: str
    label: str
    direction: str  # "higher" | "lower" | "none" (descriptor / context)
    units: str
    description: str
    paper: str

    @property
    def arrow(self) -> str:
        """↑ or ↓ for the better direction (empty for descriptors)."""
        return {"higher": "↑", "lower": "↓"}.get(self.direction, "")


METRICS = {
    m.key: m
    for m in (
        MetricInfo(
            "flow",
            "Flow",
            "higher",
            "px/frame",
            "mean adjacent-frame apparent flow F_orig",
            "Sec. 3.1, A5",
        ),
        MetricInfo(
            "turn",
            "Turn",
            "lower",
            "deg",
            "cumulative turn of the smoothed camera path Theta_s",
            "Sec. 4.3, A5",
        ),
        MetricInfo(
            "e_fit",
            "DefGS err",
            "lower",
            "",
            "DeformableGS flexible rendering error E_fit",
            "Sec. 4.4",
        ),
        MetricInfo(
            "e_med",
            "MedGS err",
            "lower",
            "",
            "MedianGS static rendering error E_med",
            "Sec. 4.4-4.5",
        ),
        MetricInfo(
            "cemr",
            "CEMR",
            "higher",
            "",
            "camera-explained motion ratio (static-render flow agreement)",
            "Sec. 4.5",
        ),
        MetricInfo(
            "sf_gap", "SF gap", "lower", "", "static-vs-flexible gap E_med - E_fit", "Sec. 4.5"
        ),
        MetricInfo(
            "e_deform",
            "Def. energy",
            "none",
            "scene units",
            "mean position-offset norm of the deformation field",
            "Sec. 4.5",
        ),
        MetricInfo(
            "e_mean",
            "Mean-collapse err",
            "lower",
            "",
            "static error of the mean-collapsed proxy (negative control)",
            "tab:static-collapse-ablation",
        ),
        MetricInfo(
            "e_image_median",
            "Img. median err",
            "lower",
            "",
            "error of the frames' temporal median image",
            "fig:image-static-proxy-ablation",
        ),
        MetricInfo(
            "e_image_mean",
            "Img. mean err",
            "lower",
            "",
            "error of the frames' temporal mean image",
            "fig:image-static-proxy-ablation",
        ),
        MetricInfo(
            "e_image_sharp",
            "Img. sharp err",
            "lower",
            "",
            "error of the sharpness-weighted mean image",
            "fig:image-static-proxy-ablation",
        ),
        MetricInfo(
            "flow_med_residual",
            "Med. flow",
            "lower",
            "px/frame",
            "end-point error, video flow vs MedianGS render flow",
            "Table A15",
        ),
        MetricInfo("psnr_med", "MedGS PSNR", "higher", "dB", "PSNR of MedianGS renders", "A6"),
        MetricInfo("ssim_med", "MedGS SSIM", "higher", "", "SSIM of MedianGS renders", "A6"),
        MetricInfo("psnr_fit", "DefGS PSNR", "higher", "dB", "PSNR of DeformableGS renders", "A6"),
        MetricInfo(
            "path_per_step",
            "Path/step",
            "none",
            "norm. units",
            "smoothed path length per step",
            "A5",
        ),
        MetricInfo("jitter", "Jitter", "none", "", "raw-to-smoothed path length ratio", "A5"),
        MetricInfo(
            "hfov_range", "FOV range", "none", "deg", "range of per-frame horizontal FOV", "A5"
        ),
        MetricInfo(
            "camera_confidence",
            "Cam. conf.",
            "higher",
            "",
            "offline camera confidence in [0,1]",
            "this tool",
        ),
    )
}
