"""Peak memory and time of rendering one ray batch (forward + backward), with and without empty-space skipping.

A realistic sparse voxel set: one synthetic nuScenes-like scan (`World(seed=0, duration_s=1)`, 32-beam
LIDAR_TOP at the real rig position, ~34k points) voxelised on the Cylinder3D grid [240, 180, 20]; random
U-Net features of 4 * width channels. P rays through random pixel centres of the six nuScenes cameras
(real rig and intrinsics), M = 458 samples in [2.3, 50] m; NeRF MLP 2 layers, 64 hidden, 16 classes;
loss = CE of the rendered logits against random labels; backward to the features and the MLP.

Memory, two honest figures per configuration, each in a fresh subprocess:
- peak RSS: after set-up and a small warm-up render, the kernel's peak-RSS counter is reset
  (`echo 5 > /proc/self/clear_refs`, Linux >= 4.0) and the current RSS noted; the figure is VmHWM minus
  that RSS after one forward + backward: the real resident peak, allocator included. The workers run
  with MALLOC_MMAP_THRESHOLD_=1 MiB so that glibc returns every freed large tensor to the kernel (with
  its default dynamic threshold, freed blocks under 32 MiB stay on the heap and the figure varies run
  to run by ~40 %);
- peak tensor bytes: a further forward + backward under torch.profiler(profile_memory=True), the maximum
  of the running sum of tensor allocations and frees (what a caching GPU allocator would need, roughly).
A dense configuration whose linear extrapolation from the previous size exceeds --max-gib is not run and
is shown as an estimate.

    python benchmarks/bench_render.py            # table for P in 1k, 4k, 16k x width 8, 32
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
from machine import machine_line, status_kib  # benchmarks/machine.py

M, NEAR, FAR, CLASSES = 458, 2.3, 50.0, 16



def _mem_available_gib() -> float:
    with open("/proc/meminfo") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("MemAvailable:")) / 2**20


def scene(P: int, width: int, seed: int = 0):
    """(SparseTensor, number of points, origins, directions, ray batch) for the benchmark scene."""
    import torch

    from segprep.geometry import invert_T
    from segprep.model.sparse import SparseTensor
    from segprep.rays.bundle import pixel_directions
    from segprep.synth import nuscenes as nu
    from segprep.synth.world import World
    from segprep.voxel_grid import VoxelGrid

    grid = VoxelGrid.preset("nuscenes")
    world = World(seed=0, duration_s=1.0)
    T_world_ego = world.ego_pose(0.5)
    T_world_lidar = T_world_ego @ nu.sensor_T(nu.LIDAR)
    pts = world.lidar_scan(T_world_lidar, nu.LIDAR_ELEVATIONS_DEG, nu.LIDAR_N_AZIMUTH, nu.LIDAR_MAX_RANGE)["points"]
    ids = np.unique(grid.linear_id(grid.point_voxels(pts)))
    idx = np.column_stack([np.zeros(len(ids), np.int64), grid.unravel(ids)])  # sorted by linear key
    feats = torch.randn((len(idx), 4 * width), generator=torch.Generator().manual_seed(seed))
    sp = SparseTensor(feats.requires_grad_(), torch.as_tensor(idx, dtype=torch.int32), grid.size, 1)

    g = np.random.default_rng(seed)
    cam = g.integers(0, len(nu.CAMERAS), P)
    T_lidar_world = invert_T(T_world_lidar)
    W, H = nu.image_size(1.0)
    o, d = np.zeros((P, 3)), np.zeros((P, 3))
    for c, ch in enumerate(nu.CAMERAS):
        sel = np.flatnonzero(cam == c)
        uv = np.column_stack([g.integers(0, W, len(sel)), g.integers(0, H, len(sel))]) + 0.5
        T_lidar_cam = T_lidar_world @ T_world_ego @ nu.sensor_T(ch)
        o[sel], d[sel] = T_lidar_cam[:3, 3], pixel_directions(nu.camera_K(ch), T_lidar_cam, uv)
    return (sp, len(pts), torch.tensor(o, dtype=torch.float32), torch.tensor(d, dtype=torch.float32),
            torch.zeros(P, dtype=torch.int64))


def tensor_peak_bytes(fn) -> int:
    """Peak of the running sum of CPU tensor allocations (+) and frees (-) recorded by torch.profiler
    (profile_memory=True) while fn runs: the tensor bytes live at the worst moment, allocator slack excluded."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                    if e.name() == "[memory]")
    cur = peak = 0
    for _, nbytes in events:
        cur += nbytes
        peak = max(peak, cur)
    return peak


def worker(P: int, width: int, skip: bool, threads: int, repeats: int) -> dict:
    import torch

    from segprep.nerf import NeRFField, render_rays
    from segprep.rays.bundle import sample_distances

    torch.set_num_threads(threads)
    sp, n_points, o, d, b = scene(P, width)
    t = torch.from_numpy(sample_distances(NEAR, FAR, M)).float()
    torch.manual_seed(0)
    field = NeRFField(4 * width, CLASSES)
    labels = torch.randint(0, CLASSES, (P,))

    def step(n):
        out = render_rays(field, sp, o[:n], d[:n], b[:n], t, skip_empty=skip)
        loss = torch.nn.functional.cross_entropy(out.logits, labels[:n])
        loss.backward()
        return out.num_nonempty

    step(min(P, 64))  # warm-up (lazy initialisation)
    field.zero_grad(set_to_none=True)
    sp.features.grad = None
    gc.collect()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    rss0 = status_kib("VmRSS")
    t0 = time.perf_counter()
    nonempty = step(P)
    times = [time.perf_counter() - t0]
    peak = status_kib("VmHWM") - rss0
    for _ in range(repeats - 1):
        field.zero_grad(set_to_none=True)
        sp.features.grad = None
        t0 = time.perf_counter()
        step(P)
        times.append(time.perf_counter() - t0)
    field.zero_grad(set_to_none=True)
    sp.features.grad = None
    tensor_peak = tensor_peak_bytes(lambda: step(P))
    return {"rays": P, "width": width, "skip": skip, "peak_mib": peak / 1024, "tensor_mib": tensor_peak / 2**20,
            "seconds": statistics.median(times),
            "nonempty": nonempty / (P * M), "voxels": int(sp.indices.shape[0]), "points": n_points}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, nargs="+", default=[1000, 4000, 16000])
    ap.add_argument("--widths", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--threads", type=int, default=min(os.cpu_count() or 1, 2))
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per configuration (memory: the first)")
    ap.add_argument("--max-gib", type=float, default=None,
                    help="do not run a dense configuration estimated above this (default 60%% of MemAvailable)")
    ap.add_argument("--worker", nargs=3, type=int, metavar=("RAYS", "WIDTH", "SKIP"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        P, width, skip = args.worker
        print(json.dumps(worker(P, width, bool(skip), args.threads, args.repeats)))
        return

    import torch

    limit = args.max_gib if args.max_gib is not None else 0.6 * _mem_available_gib()
    line = machine_line(f"{_mem_available_gib():.1f} GiB available", f"torch {torch.__version__}",
                        f"{args.threads} threads")
    print(f"machine: {line}")
    rows, last = [], {}
    for width in args.widths:
        for P in sorted(args.rays):
            for skip in (True, False):
                key = (width, skip)
                est = None
                if key in last:
                    est = last[key][1] * P / last[key][0] / 1024
                if not skip and est is not None and est > limit:
                    rows.append({"rays": P, "width": width, "skip": skip, "peak_mib": est * 1024, "est": True})
                    continue
                cmd = [sys.executable, __file__, "--threads", str(args.threads), "--repeats", str(args.repeats), "--worker", str(P), str(width),
                       str(int(skip))]
                env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": str(1 << 20)}
                res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
                if res.returncode != 0:
                    sys.exit(f"worker {P} {width} {skip} failed:\n{res.stderr}")
                r = json.loads(res.stdout.strip().splitlines()[-1])
                rows.append(r)
                last[key] = (P, r["peak_mib"])
    info = next(r for r in rows if "voxels" in r)
    print(f"scene: {info['points']} LiDAR points -> {info['voxels']} occupied voxels; M = {M} samples per ray")
    print()
    print("| rays P | width (channels) | skipping | samples through MLP | peak RSS MiB | peak tensor MiB | median s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if r.get("est"):
            print(f"| {r['rays']} | {r['width']} ({4 * r['width']}) | off | 100 % | ~{r['peak_mib']:.0f} "
                  f"(extrapolated, not run) | - | - |")
        else:
            print(f"| {r['rays']} | {r['width']} ({4 * r['width']}) | {'on' if r['skip'] else 'off'} | "
                  f"{100 * r['nonempty']:.1f} % | {r['peak_mib']:.0f} | {r['tensor_mib']:.0f} | {r['seconds']:.2f} |")


if __name__ == "__main__":
    main()
