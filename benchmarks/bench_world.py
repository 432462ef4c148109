"""Synthetic-world timings: camera renders and LiDAR sweeps (median and min seconds over a few runs).

Run pinned to one core, as the dataset-size budget assumes:
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 taskset -c 0 python benchmarks/bench_world.py
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from segprep.geometry import make_T, rot_z
from segprep.synth.world import World
from machine import machine_line  # benchmarks/machine.py

R_EGO_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
K_FULL = np.array([[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]])  # nuScenes CAM_FRONT-like
CAMERA_YAWS = np.radians([0.0, -55.0, 55.0, 180.0, -110.0, 110.0])  # the six nuScenes camera headings



def timings(fn, runs: int, per: int = 1) -> tuple[float, float]:
    """(median, min) seconds of `runs` calls of fn, divided by `per` (calls that do `per` units of work)."""
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) / per)
    return statistics.median(times), min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per case (each render case cycles 6 cameras)")
    args = ap.parse_args()
    build = timings(lambda: World(seed=0, duration_s=20.0), args.runs)
    world = World(seed=0, duration_s=20.0)
    ego = world.ego_pose(5.0)
    cams = [ego @ make_T(rot_z(y) @ R_EGO_CAM, [1.5 if abs(y) < 2 else 0.0, 0.0, 1.55]) for y in CAMERA_YAWS]

    def renders(scale):
        K = K_FULL.copy()
        K[:2] *= scale
        h, w = round(900 * scale), round(1600 * scale)
        return lambda: [world.render(T, K, h, w) for T in cams]

    nusc = (ego @ make_T(np.eye(3), [0.9, 0.0, 1.84]), np.linspace(-30.0, 10.0, 32), 1090, 70.0)
    kitti = (ego @ make_T(np.eye(3), [0.8, 0.0, 1.73]), np.linspace(-25.0, 3.0, 64), 2000, 120.0)
    n_nusc, n_kitti = len(world.lidar_scan(*nusc)["points"]), len(world.lidar_scan(*kitti)["points"])
    rows = [
        ("world build (20 s drive)", build, f"{len(world.instances)} instances"),
        ("render 1600x900 (per camera)", timings(renders(1.0), args.runs, 6), "6 camera headings per run"),
        ("render 400x225 (per camera)", timings(renders(0.25), args.runs, 6), "6 camera headings per run"),
        ("lidar 32-beam x 1090", timings(lambda: world.lidar_scan(*nusc), args.runs), f"{n_nusc} points"),
        ("lidar 64-beam x 2000", timings(lambda: world.lidar_scan(*kitti), args.runs), f"{n_kitti} points"),
    ]
    print(f"machine: {machine_line(f'numpy {np.__version__}')}")
    print(f"{'case':32s} {'median s':>9s} {'min s':>7s}  note")
    for name, (med, best), note in rows:
        print(f"{name:32s} {med:9.3f} {best:7.3f}  {note}")


if __name__ == "__main__":
    main()
