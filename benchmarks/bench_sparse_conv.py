"""Benchmark: the pure-PyTorch sparse backend on a synthetic nuScenes-size scan (~33k points).

Times forward and forward + backward of one SubMConv3d 3^3 32 -> 32 (kernel map built once, outside
the timing, as within a forward pass; its build time is shown separately) and of Cylinder3D at width
8 and 32 (training mode, batch of one scan, loss = sum of point logits), at each thread count.
Run: python benchmarks/bench_sparse_conv.py [--repeats 3] [--threads 1,2] [--widths 8,32]
Figures are medians (and minima) of the repeats after one warm-up; the load from other processes is
printed. On a CPU shared with other jobs, run with OMP_WAIT_POLICY=PASSIVE: OpenMP's default spin-waiting
makes more than one thread many times slower there (the threads spin on cores other processes need).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from segprep.model import Cylinder3D, SparseTensor, SubMConv3d
from segprep.model.sparse import subm_map
from segprep.synth import nuscenes as synth_nusc
from segprep.synth.world import World
from machine import machine_line  # benchmarks/machine.py



def scan() -> torch.Tensor:
    """One 32-beam synthetic nuScenes sweep: (N, 4) x, y, z, intensity (0-255)."""
    world = World(seed=0, duration_s=1)
    T = world.ego_pose(0.0) @ synth_nusc.sensor_T(synth_nusc.LIDAR)
    s = world.lidar_scan(T, synth_nusc.LIDAR_ELEVATIONS_DEG, synth_nusc.LIDAR_N_AZIMUTH, synth_nusc.LIDAR_MAX_RANGE)
    return torch.from_numpy(np.column_stack([s["points"], s["intensity"] * 255]).astype(np.float32))


def timed(fn, repeats: int) -> tuple[float, float]:
    """(median, min) seconds over `repeats` runs after one warm-up."""
    fn()
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs), min(runs)


def bench_conv(points, repeats):
    torch.manual_seed(0)
    model = Cylinder3D(16, width=8, backend="torch")
    _, _, ind, _, b = model.voxelize([points])
    x = SparseTensor(torch.randn(ind.shape[0], 32), ind, model.grid.size, b)
    conv = SubMConv3d(32, 32, 3)
    build = timed(lambda: subm_map(x, (3, 3, 3)), repeats)
    conv(x)  # caches the map on x's index set
    f = x.features.clone().requires_grad_(True)

    def fwd():
        with torch.no_grad():
            conv(x)

    def fwd_bwd():
        conv(x.replace_features(f)).features.sum().backward()

    return ind.shape[0], build[0], timed(fwd, repeats), timed(fwd_bwd, repeats)


def bench_model(points, width, repeats):
    torch.manual_seed(0)
    model = Cylinder3D(16, width=width, backend="torch").train()

    def fwd():
        with torch.no_grad():
            model([points])

    def fwd_bwd():
        model.zero_grad(set_to_none=True)
        model([points])["point_logits"].sum().backward()

    return timed(fwd, repeats), timed(fwd_bwd, repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--widths", default="8,32")
    args = ap.parse_args()
    points = scan()
    print(f"machine: {machine_line(f'torch {torch.__version__}')}")
    print(f"{'case':<60} {'threads':>7} {'fwd ms (min)':>15} {'fwd+bwd ms (min)':>17}")

    def row(name, n, f, fb):
        print(f"{name:<60} {n:>7} {f[0] * 1e3:>8.1f} ({f[1] * 1e3:>5.0f}) {fb[0] * 1e3:>9.1f} ({fb[1] * 1e3:>5.0f})",
              flush=True)

    for n in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(n)
        voxels, build, f, fb = bench_conv(points, args.repeats)
        row(f"SubMConv3d 3^3 32->32 ({voxels} voxels; map build {build * 1e3:.0f} ms)", n, f, fb)
        for w in (int(x) for x in args.widths.split(",")):
            row(f"Cylinder3D width {w}, 1 scan of {len(points)} points", n, *bench_model(points, w, args.repeats))
    print(f"load average after: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
