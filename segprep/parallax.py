"""The parallax report: how far plain projection (camera placed at the LiDAR time) is off.

Per view:
- dt_us: t_lidar_us - t_cam_us, the LiDAR-camera time offset (nuScenes cameras fire 0-45 ms
  before the LiDAR keyframe; 0 for KITTI);
- displacement_m: distance between the camera centres of views/T_lidar_cam (capture time) and
  views/T_lidar_cam_lidar_time (rig only, as if the camera fired at the LiDAR time);
- shift_px: median pixel distance between projecting the scan's points with the two poses, over
  the points that are seen under both (inside the image, in front, distance within [near, far]);
- points: how many points that median is over.

The library returns arrays; `format_parallax` makes the tables `segprep parallax` prints, `parallax_json`
its --json document.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from segprep.rays.bundle import DEFAULT_FAR, DEFAULT_NEAR, check_distance_range
from segprep.rays.cover import Camera, project_points
from segprep.store import open_store
from segprep.store.tables import StoreScans, read_view_calibration
from segprep.strict_json import finite


def view_parallax(points: np.ndarray, K: np.ndarray, T_lidar_cam: np.ndarray, T_lidar_cam_lidar_time: np.ndarray,
                  hw: tuple[int, int], near: float = DEFAULT_NEAR, far: float = DEFAULT_FAR) -> tuple[float, float, int]:
    """(camera displacement m, median pixel shift px (NaN if no point), number of points) of one view, from the
    scan's points (N, 3) in the LiDAR frame, K (3, 3) and the two camera -> LiDAR transforms (4, 4)."""
    cam_t = Camera(K, T_lidar_cam, hw)
    cam_l = Camera(K, T_lidar_cam_lidar_time, hw)
    uv_t, _, seen_t = project_points(points, cam_t, near, far)
    uv_l, _, seen_l = project_points(points, cam_l, near, far)
    both = seen_t & seen_l
    shift = np.linalg.norm(uv_t[both] - uv_l[both], axis=1)
    displacement = float(np.linalg.norm(cam_t.origin - cam_l.origin))
    return displacement, float(np.median(shift)) if len(shift) else float("nan"), int(both.sum())


def parallax_report(store: str | Path, root: str | Path, *, dataset: str | None = None, near: float = DEFAULT_NEAR,
                    far: float = DEFAULT_FAR, progress: Callable[[Iterable], Iterable] = lambda it: it) -> dict:
    """Per-view arrays (see the module doc) for every view of the store; scans read from `root`."""
    check_distance_range(near, far)

    top = open_store(store, dataset=dataset, reads=())  # the views table only
    views = top["views"]
    scans = StoreScans(top, Path(root), top.attrs["segprep"]["dataset"])
    calib = read_view_calibration(top, store)
    K, T, TL = calib["K"], calib["T_lidar_cam"], calib["T_lidar_cam_lidar_time"]
    hw = np.asarray(views["hw"][...], dtype=np.int64)
    scan_index = np.asarray(views["scan_index"][...], dtype=np.int64)
    n = len(hw)
    disp = np.zeros(n)
    shift = np.full(n, np.nan)
    count = np.zeros(n, dtype=np.int64)
    for i in progress(range(n)):
        pts = scans.points(int(scan_index[i]))
        disp[i], shift[i], count[i] = view_parallax(pts, K[i], T[i], TL[i], (int(hw[i, 0]), int(hw[i, 1])), near, far)
    return {
        "camera": np.array(views["camera"][...].tolist(), dtype=object),
        "scan": np.array(views["scan"][...].tolist(), dtype=object),
        "dt_us": np.asarray(views["t_lidar_us"][...], dtype=np.int64) - np.asarray(views["t_cam_us"][...], dtype=np.int64),
        "displacement_m": disp,
        "shift_px": shift,
        "points": count,
        "near": near,
        "far": far,
    }


def camera_summary(report: dict) -> list[dict]:
    """One row per camera (first-seen order): views, time offset, displacement and pixel shift statistics."""
    rows = []
    cams = list(dict.fromkeys(report["camera"].tolist()))
    for cam in cams:
        m = report["camera"] == cam
        dt = report["dt_us"][m] / 1000.0
        disp = report["displacement_m"][m]
        shift = report["shift_px"][m]
        finite = shift[np.isfinite(shift)]
        rows.append({
            "camera": cam, "views": int(m.sum()),
            "dt_ms_mean": float(dt.mean()), "dt_ms_min": float(dt.min()), "dt_ms_max": float(dt.max()),
            "displacement_m_mean": float(disp.mean()), "displacement_m_max": float(disp.max()),
            "shift_px_median": float(np.median(finite)) if len(finite) else float("nan"),
            "shift_px_max": float(finite.max()) if len(finite) else float("nan"),
        })
    return rows


def parallax_json(report: dict, per_view: bool = True) -> dict:
    """The report as a JSON document (`segprep parallax --json`): the camera summary, and the views; a shift no
    point gives is null, not NaN (which strict JSON parsers refuse)."""
    cameras = camera_summary(report)
    if not per_view:
        return finite({"cameras": cameras})
    views = [{"camera": report["camera"][i], "scan": report["scan"][i], "dt_us": int(report["dt_us"][i]),
              "displacement_m": float(report["displacement_m"][i]), "shift_px": float(report["shift_px"][i]),
              "points": int(report["points"][i])} for i in range(len(report["camera"]))]
    return finite({"views": views, "cameras": cameras})


def format_parallax(report: dict, per_view: bool = True) -> str:
    lines = []
    if per_view:
        lines.append(f"{'view':>5}  {'camera':<16} {'dt (ms)':>8} {'camera moved (m)':>17} {'median shift (px)':>18} "
                     f"{'points':>7}")
        for i in range(len(report["camera"])):
            lines.append(f"{i:>5}  {report['camera'][i]:<16} {report['dt_us'][i] / 1000:>8.1f} "
                         f"{report['displacement_m'][i]:>17.3f} {report['shift_px'][i]:>18.2f} {report['points'][i]:>7}")
        lines.append("")
    lines.append(f"{'camera':<16} {'views':>5} {'dt mean (ms)':>12} {'dt range (ms)':>15} {'moved mean (m)':>14} "
                 f"{'moved max (m)':>13} {'shift median (px)':>17} {'shift max (px)':>14}")
    for r in camera_summary(report):
        lines.append(f"{r['camera']:<16} {r['views']:>5} {r['dt_ms_mean']:>12.1f} "
                     f"{r['dt_ms_min']:>7.1f}..{r['dt_ms_max']:<6.1f} {r['displacement_m_mean']:>14.3f} "
                     f"{r['displacement_m_max']:>13.3f} {r['shift_px_median']:>17.2f} {r['shift_px_max']:>14.2f}")
    lines.append(f"(shift: median over points seen under both poses, distance in [{report['near']}, {report['far']}] m; "
                 "dt = t_lidar - t_cam)")
    return "\n".join(lines)
