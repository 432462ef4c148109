"""Benchmark: `segprep rays --min-cover` per view on full-resolution synthetic nuScenes (1600x900).

For every view: ms per view and rays per view of the min cover (visibility, candidates, exact
traversals, aimed rays, greedy cover, full verification by marching every sample), the same for
one ray per projected point, and a LOWER BOUND on the optimal cover: the LP relaxation of the
view's set cover over the SAME candidate rays (one per seen point, plus the rays aimed inside
voxels no point ray reaches), solved with scipy.optimize.linprog(method="highs"). The bound is
relative to that candidate set: a cover using rays outside it could be smaller still.

Training augments each scan (segprep.train.augment.augmentation: rotation, flip, scale, translation of the points
and the rays alike) and voxelises it again, and that map does not carry the grid onto itself: the last column
is the fraction of the augmented scan's visible voxels the augmented min-cover rays still traverse, median
and min over --draws draws of the default augmentation.

Targets (issue 4): <= 100 ms per view on one core, cover <= 1.15 x the LP bound.
Run: python benchmarks/bench_rays.py [--root DIR] [--repeats 3]   (it pins itself to one core and
one thread per library, like `taskset -c 0` with OMP/OPENBLAS/MKL_NUM_THREADS=1).
"""

from __future__ import annotations

import os

from machine import ONE_THREAD, machine_line  # benchmarks/machine.py

os.environ.update(ONE_THREAD)  # before numpy is imported

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from scipy.optimize import linprog  # noqa: E402

from segprep.datasets import open_dataset  # noqa: E402
from segprep.rays.bundle import stored_rays  # noqa: E402
from segprep.rays.cover import Camera, Sampling, min_cover, project_points, visible_voxels  # noqa: E402
from segprep.store import open_store  # noqa: E402
from segprep.store.calib import write_calibration  # noqa: E402
from segprep.train.config import TrainConfig  # noqa: E402
from segprep.train.augment import augmentation, transform_rays  # noqa: E402
from segprep.voxel_grid import VoxelGrid  # noqa: E402


def lp_bound(rays: np.ndarray, vox: np.ndarray, n_rays: int) -> float:
    """Optimum of min sum x s.t. every voxel covered (A x >= 1), 0 <= x <= 1."""
    n_vox = int(vox.max()) + 1
    A = sp.csr_matrix((np.ones(len(rays)), (vox, rays)), shape=(n_vox, n_rays))
    res = linprog(np.ones(n_rays), A_ub=-A, b_ub=-np.ones(n_vox), bounds=(0, 1), method="highs")
    if res.status != 0:
        raise RuntimeError(f"linprog failed: {res.message}")
    return float(res.fun)


def covered_after_augmentation(pts: np.ndarray, cam: Camera, res, sampling: Sampling, draws: int,
                                seed: int = 0) -> list[float]:
    """Per draw of the default training augmentation: the fraction of the augmented seen points' voxels that
    the augmented rays' samples fall in (the grid's voxel function, as min_cover's own check)."""
    _, seen, _, _ = visible_voxels(pts, cam, sampling)
    grid, t, rng = sampling.grid, sampling.t, np.random.default_rng(seed)
    fractions = []
    for _ in range(draws):
        A, shift = augmentation(rng, TrainConfig())
        visible = np.unique(grid.linear_id(grid.point_voxels(pts[seen] @ A.T + shift)))
        o, d = transform_rays(A, shift, np.broadcast_to(res.origin, res.directions.shape), res.directions)
        traversed = grid.cartesian_sample_ids(o[:, None, :] + t[None, :, None] * d[:, None, :])
        fractions.append(np.isin(visible, traversed).mean())
    return fractions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, help="a synthetic nuScenes dataset (default: write one, 2 scans, 1600x900)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per view (median and min reported)")
    ap.add_argument("--draws", type=int, default=5, help="augmentation draws per view (last column)")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one core")
    args = ap.parse_args()
    if not args.no_pin:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    print(f"machine: {machine_line(f'numpy {np.__version__}, scipy {scipy.__version__}')}")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.root
        if root is None:
            from segprep.synth import synthesize

            t0 = time.perf_counter()
            root = synthesize("nuscenes", Path(tmp) / "nuscenes", scans=2)
            print(f"wrote synthetic nuScenes (2 scans, 1600x900) in {time.perf_counter() - t0:.1f} s")
        store = Path(tmp) / "s.zarr"
        reader = open_dataset("nuscenes", root)
        write_calibration(reader, store, set(), {"labeled_fraction": None, "split_seed": 0, "labeled_list": None})
        views = open_store(store)["views"]
        sampling = Sampling(VoxelGrid.preset("nuscenes"))
        rows = []
        cache: dict[int, np.ndarray] = {}
        for i in range(views.attrs["count"]):
            k = int(views["scan_index"][i])
            if k not in cache:
                cache[k] = reader.load(reader.scans[k]).points[:, :3].astype(np.float64)
            pts = cache[k]
            cam = Camera(views["K"][i], views["T_lidar_cam"][i], tuple(int(x) for x in views["hw"][i]))
            min_cover(pts, cam, sampling)  # warm-up
            times, res = [], None
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                res = min_cover(pts, cam, sampling, return_incidence=True)
                times.append(1e3 * (time.perf_counter() - t0))
            per_point = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                uv, _, seen = project_points(pts, cam, sampling.near, sampling.far)
                stored_rays(cam.K, cam.T_lidar_cam, cam.hw, uv[seen])
                per_point.append(1e3 * (time.perf_counter() - t0))
            augmented = covered_after_augmentation(pts, cam, res, sampling, args.draws, seed=i)
            r, v, n = res.incidence
            bound = lp_bound(r, v, n)
            rows.append({"view": i, "camera": str(views["camera"][i]), "seen": res.stats["seen_points"],
                         "visible": res.visible, "candidates": n, "aimed": res.stats["aimed"],
                         "aimed_rays": res.stats["aimed_rays"], "rays": len(res.uv),
                         "ms": statistics.median(times), "ms_min": min(times), "pp_ms": statistics.median(per_point),
                         "lp": bound, "parts": res.stats["ms"], "covered": res.covered / res.visible,
                         "augmented": augmented})
    print()
    print("| view | camera | seen points (= rays, one per point) | visible voxels | min-cover rays | rays / point rays "
          "| LP bound | rays / LP | ms per view (median, min) | ms, one ray per point | covered | covered after "
          "augmentation (median, min) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['view']} | {r['camera']} | {r['seen']} | {r['visible']} | {r['rays']} | "
              f"{r['rays'] / r['seen']:.3f} | {r['lp']:.1f} | {r['rays'] / r['lp']:.3f} | "
              f"{r['ms']:.1f}, {r['ms_min']:.1f} | {r['pp_ms']:.1f} | {r['covered']:.3f} | "
              f"{np.median(r['augmented']):.3f}, {min(r['augmented']):.3f} |")
    ms = np.array([r["ms"] for r in rows])
    gap = np.array([r["rays"] / r["lp"] for r in rows])
    ratio = sum(r["rays"] for r in rows) / sum(r["seen"] for r in rows)
    parts = {k: statistics.mean(r["parts"][k] for r in rows) for k in rows[0]["parts"]}
    print()
    print(f"views {len(rows)}: min-cover {ms.mean():.1f} ms per view on average (median {np.median(ms):.1f}, max "
          f"{ms.max():.1f}; target 100) -- " + ", ".join(f"{k} {x:.1f}" for k, x in parts.items()))
    print(f"rays per view: min-cover mean {np.mean([r['rays'] for r in rows]):.1f}, one ray per seen point mean "
          f"{np.mean([r['seen'] for r in rows]):.1f}: ratio {ratio:.3f}")
    print(f"cover / LP lower bound (over the candidate set): mean {gap.mean():.3f}, max {gap.max():.3f} (target 1.15); "
          f"candidates per view {np.mean([r['candidates'] for r in rows]):.0f}, of which "
          f"{np.mean([r['aimed_rays'] for r in rows]):.0f} aimed inside the {np.mean([r['aimed'] for r in rows]):.0f} "
          "voxels no point's ray reaches")
    aug = np.concatenate([r["augmented"] for r in rows])
    print(f"after the default training augmentation ({args.draws} draws per view): the min-cover rays traverse "
          f"{np.median(aug):.3f} of the visible voxels (median; min {aug.min():.3f}, max {aug.max():.3f})")
    print("targets:", "met" if ms.max() <= 100 and gap.max() <= 1.15 else "NOT met")


if __name__ == "__main__":
    main()
