"""The parallax report as a plot: per camera the pixel shift of plain projection (segprep.parallax)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from segprep.viz.image import write_figure
from segprep.viz.source import refuse_inside_inputs

__all__ = ["parallax_figure", "parallax_plot"]


def parallax_plot(report: dict, out: str | Path, dpi: int = 100) -> Path:
    """PNG from a `segprep.parallax.parallax_report` dict: per camera a bar of the median pixel shift over its
    views with every view's median as a dot, and a second panel of the LiDAR-camera time offset and the camera
    displacement between the two times. matplotlib (Agg) is imported here."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from segprep.parallax import camera_summary

    rows = camera_summary(report)
    cams = [r["camera"] for r in rows]
    x = np.arange(len(cams))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=dpi)
    med = np.array([r["shift_px_median"] for r in rows], dtype=np.float64)
    a1.bar(x, np.nan_to_num(med), color="#384d8f", label="median over views")
    cam_arr = np.asarray(report["camera"])
    for j, cam in enumerate(cams):
        s = np.asarray(report["shift_px"], dtype=np.float64)[cam_arr == cam]
        a1.plot(np.full(len(s), x[j]), s, "o", color="#e38a2b", markersize=4,
                label="one view" if j == 0 else None)
    for j, m in enumerate(med):
        a1.annotate("n/a" if np.isnan(m) else f"{m:.1f}", (x[j], 0 if np.isnan(m) else m), ha="center",
                    va="bottom", fontsize=8, xytext=(0, 2), textcoords="offset points")
    a1.set_xticks(x, cams, rotation=30, ha="right", fontsize=8)
    a1.set_ylabel("median pixel shift of plain projection (px)")
    a1.set_title("parallax: capture-time pose vs. camera at the LiDAR time", fontsize=10)
    a1.legend(fontsize=8)
    dt = np.array([r["dt_ms_mean"] for r in rows])
    disp = np.array([r["displacement_m_mean"] for r in rows])
    w = 0.38
    a2.bar(x - w / 2, dt, w, color="#384d8f", label="t_lidar - t_cam (ms), mean")
    a2b = a2.twinx()
    a2b.bar(x + w / 2, disp, w, color="#e38a2b", label="camera moved (m), mean")
    a2.set_xticks(x, cams, rotation=30, ha="right", fontsize=8)
    a2.set_ylabel("time offset (ms)")
    a2b.set_ylabel("camera displacement (m)")
    a2.set_title("time offset and ego motion per camera", fontsize=10)
    h1, l1 = a2.get_legend_handles_labels()
    h2, l2 = a2b.get_legend_handles_labels()
    a2.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper left")
    fig.suptitle(f"{len(report['camera'])} views; shift = median over points seen under both poses, distance in "
                 f"[{report['near']}, {report['far']}] m", fontsize=9)
    fig.tight_layout()
    try:
        return write_figure(out, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))
    finally:
        plt.close(fig)


def parallax_figure(out: str | Path, *, store: str | Path, root: str | Path, dataset: str | None = None,
                    near: float | None = None, far: float | None = None, progress=lambda it: it) -> Path:
    """Compute the parallax report of the store (segprep.parallax.parallax_report) and plot it."""
    from segprep.parallax import parallax_report
    from segprep.rays.bundle import DEFAULT_FAR, DEFAULT_NEAR

    refuse_inside_inputs(out, root=root, store=store)  # before the report, which reads every scan
    report = parallax_report(store, root, dataset=dataset, near=DEFAULT_NEAR if near is None else near,
                             far=DEFAULT_FAR if far is None else far, progress=progress)
    return parallax_plot(report, out)
