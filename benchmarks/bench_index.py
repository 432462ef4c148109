"""What a process pays to know the scans of nuScenes v1.0-trainval: the dataset's JSON tables, LiDAR only
(eval, predict, a validation split the store lacks) or with the cameras (calib), or a store's scans table
(rays, train, viz).

Writes tables of trainval's size (850 scenes, 34,000 samples, 77 sample_data and ego_pose rows per sample as
in trainval: ~2.6 M each, ~1.7 GB of JSON) and a store's scans table, then times each way in a fresh
process, with its peak memory (VmHWM):
    python benchmarks/bench_index.py [--scale 1.0] [--runs 3] [--dir DIR]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from data_dirs import build_once
from machine import machine_line  # benchmarks/machine.py

SAMPLES_PER_SCENE = 40
ROWS_PER_SAMPLE = 77  # trainval: 2,631,083 sample_data rows for 34,149 samples
CHANNELS = ("LIDAR_TOP", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT",
            "CAM_FRONT_LEFT", "RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT",
            "RADAR_BACK_RIGHT")  # the key frames of a sample, in this order; the other rows are sweeps


def write_tables(root: Path, scale: float) -> None:
    """v1.0-trainval/*.json of `scale` x trainval's scenes, with real field sets and full-precision floats
    (JSON size is what parsing costs)."""
    from segprep.datasets.nuscenes import official_splits
    from segprep.labels import NUSCENES_CATEGORIES

    rng = np.random.default_rng(0)
    counter = iter(range(1 << 62))

    def token() -> str:
        return f"{next(counter):032x}"

    out = root / "v1.0-trainval"
    out.mkdir(parents=True, exist_ok=True)
    splits = official_splits()
    names = (splits["train"] + splits["val"])[:max(1, round(850 * scale))]
    sensors = [{"token": token(), "channel": c, "modality": c.split("_")[0].lower()} for c in CHANNELS]
    K = [[1266.417203046554, 0.0, 816.2670197447984], [0.0, 1266.417203046554, 491.50706579294757], [0.0, 0.0, 1.0]]
    calibrated = [{"token": token(), "sensor_token": s["token"], "translation": rng.random(3).tolist(),
                   "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": K if c.startswith("CAM") else []}
                  for s, c in zip(sensors, CHANNELS)]
    scenes, samples, sample_data, poses, lidarseg = [], [], [], [], []
    t = 1533151603547590
    for name in names:
        scene = token()
        tokens = [token() for _ in range(SAMPLES_PER_SCENE)]
        scenes.append({"token": scene, "log_token": token(), "nbr_samples": len(tokens),
                       "first_sample_token": tokens[0], "last_sample_token": tokens[-1], "name": name,
                       "description": "synthetic"})
        for k, s in enumerate(tokens):
            t += 500_000
            samples.append({"token": s, "timestamp": t, "prev": tokens[k - 1] if k else "",
                            "next": tokens[k + 1] if k + 1 < len(tokens) else "", "scene_token": scene})
            xyz = rng.random((ROWS_PER_SAMPLE, 3)) * 1000.0
            for j in range(ROWS_PER_SAMPLE):
                c = CHANNELS[j % len(CHANNELS)]
                pose, sd = token(), token()
                poses.append({"token": pose, "timestamp": t - j * 1000, "rotation": [0.9999, 0.0, 0.0, 0.0141],
                              "translation": xyz[j].tolist()})
                camera = c.startswith("CAM")
                sample_data.append({
                    "token": sd, "sample_token": s, "ego_pose_token": pose,
                    "calibrated_sensor_token": calibrated[j % len(CHANNELS)]["token"], "timestamp": t - j * 1000,
                    "fileformat": "jpg" if camera else "pcd", "is_key_frame": j < len(CHANNELS), "height": 900 if camera else 0, "width": 1600 if camera else 0,
                    "filename": f"{'samples' if j < len(CHANNELS) else 'sweeps'}/{c}/n015-2018-07-24-11-22-45+0800__"
                                f"{c}__{t - j * 1000}.{'jpg' if camera else 'pcd.bin'}", "prev": "", "next": ""})
                if j == 0:
                    lidarseg.append({"token": token(), "sample_data_token": sd,
                                     "filename": f"lidarseg/v1.0-trainval/{sd}_lidarseg.bin"})
    category = [{"token": token(), "name": n, "description": "", "index": i} for i, n in enumerate(NUSCENES_CATEGORIES)]
    for name, rows in (("scene", scenes), ("sample", samples), ("sample_data", sample_data), ("ego_pose", poses),
                       ("calibrated_sensor", calibrated), ("sensor", sensors), ("lidarseg", lidarseg),
                       ("category", category)):
        (out / f"{name}.json").write_text(json.dumps(rows, indent=0))


def write_store(root: Path, store: Path) -> None:
    """A store whose scans table is that of the tables' scans (calib's columns; no views, masks or rays)."""
    import zarr

    from segprep.datasets import open_dataset
    from segprep.store.calib import scans_table
    from segprep.store.store import write_table

    reader = open_dataset("nuscenes", root, split="all", cameras=False)
    top = zarr.open_group(str(store), mode="w", zarr_format=3)
    write_table(top, "scans", scans_table(reader.scans, [34_000] * len(reader.scans), set()))


TABLES = """
from segprep.datasets import open_dataset
reader = open_dataset("nuscenes", ROOT, split="all", cameras={cameras})
"""
STORE = """
import zarr
from segprep.datasets import open_dataset
from segprep.store.tables import read_scans
reader = open_dataset("nuscenes", ROOT, version="v1.0-trainval", split="all", cameras=False,
                      scans=read_scans(zarr.open_group(STORE, mode="r")))
"""
# VmHWM, not getrusage's ru_maxrss: Linux carries ru_maxrss over exec, so a child would report its parent's
PROBE = """
import re, sys, time
ROOT, STORE = sys.argv[1], sys.argv[2]
t0 = time.perf_counter()
{code}
seconds = time.perf_counter() - t0
with open("/proc/self/status") as f:
    peak_kib = re.search(r"VmHWM:\\s+(\\d+) kB", f.read()).group(1)
print(seconds, peak_kib, len(reader.scans))
"""


def measure(code: str, root: Path, store: Path) -> tuple[float, float, int]:
    """(seconds, peak RSS GiB, scans) of `code` in a fresh interpreter (imports excluded from the time)."""
    imports = "import numpy, zarr, segprep.datasets.nuscenes, segprep.store.calib\n"
    r = subprocess.run([sys.executable, "-c", imports + PROBE.format(code=code), str(root), str(store)],
                       capture_output=True, text=True, check=True)
    seconds, peak_kib, scans = r.stdout.split()
    return float(seconds), int(peak_kib) / 2**20, int(scans)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of trainval's 850 scenes")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--dir", type=Path, default=None,
                    help="keep the tables and the store here, and reuse them when there (default: a temporary folder)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        where = a.dir or Path(tmp)
        root, store = where / "nuscenes", where / "store.zarr"

        def build() -> None:
            write_tables(root, a.scale)
            write_store(root, store)

        build_once(where, [root, store], {"scale": a.scale}, build)
        n = len(json.loads((root / "v1.0-trainval" / "sample.json").read_text()))
        size = sum(p.stat().st_size for p in (root / "v1.0-trainval").iterdir())
        rows = []
        cases = (("the dataset's JSON tables, LiDAR only", TABLES.format(cameras=False)),
                 ("the dataset's JSON tables, with the cameras", TABLES.format(cameras=True)),
                 ("the store's scans table", STORE))
        for what, code in cases:
            runs = [measure(code, root, store) for _ in range(a.runs)]
            assert {r[2] for r in runs} == {n}
            rows.append((what, statistics.median(r[0] for r in runs), max(r[1] for r in runs)))
    print(f"nuScenes tables: {n} samples, {size / 2**30:.2f} GiB of JSON; {a.runs} runs each, a fresh process per run")
    print("| scans read from | s (median) | peak RSS GiB (max) |\n|---|---|---|")
    for what, seconds, rss in rows:
        print(f"| {what} | {seconds:.2f} | {rss:.2f} |")
    print(f"tables (LiDAR only) / store: {rows[0][1] / rows[-1][1]:.0f}x the time, {rows[0][2] / rows[-1][2]:.0f}x "
          "the memory")
    print(machine_line(f"numpy {np.__version__}"))


if __name__ == "__main__":
    main()
