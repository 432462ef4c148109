"""Benchmark: what the CRC-32C after zstd (segprep.store.integrity.CHUNK_COMPRESSORS) costs a store's writes and
reads, against zstd alone (stores written before it), on arrays of the real shapes.

- masks `segments`: (V, 900, 1600) uint16 segment maps of a nuScenes image, one chunk per view, 16 views per shard;
  the maps are Voronoi cells of ~100 seeds (piecewise constant, as SAM / SLIC maps are);
- rays `direction`: (V, R, 3) float32 unit vectors in random order (R = 33,340, the synthetic views' capacity).

Each codec writes and reads the same arrays in a fresh directory; the two alternate for --repeats rounds, and the
table gives the medians and their ratio.

Run: python benchmarks/bench_store_codecs.py [--views 32] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from machine import machine_line  # benchmarks/machine.py
from segprep.store.integrity import CHUNK_COMPRESSORS


def segment_maps(views: int, h: int = 900, w: int = 1600, seeds: int = 100) -> np.ndarray:
    """(views, h, w) uint16 Voronoi cells of `seeds` random points per view (ids 1..seeds)."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h:4, 0:w:4]  # nearest seed on a 4-px grid, then upsampled: blocky edges, as masks have
    out = np.empty((views, h, w), np.uint16)
    for v in range(views):
        p = rng.random((seeds, 2)) * (h, w)
        d = (yy[..., None] - p[:, 0]) ** 2 + (xx[..., None] - p[:, 1]) ** 2
        out[v] = np.repeat(np.repeat(d.argmin(-1).astype(np.uint16) + 1, 4, 0), 4, 1)[:h, :w]
    return out


def unit_directions(views: int, rays: int = 33340) -> np.ndarray:
    d = np.random.default_rng(1).standard_normal((views, rays, 3)).astype(np.float32)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def write_read(data: np.ndarray, compressors) -> tuple[float, float, int]:
    """(write s, read s, bytes on disk) of `data` as a segprep-sharded array (a chunk per view, 16 per shard)."""
    with tempfile.TemporaryDirectory() as tmp:
        group = zarr.open_group(tmp, mode="w", zarr_format=3)
        a = group.create_array("a", shape=data.shape, dtype=data.dtype, chunks=(1, *data.shape[1:]),
                               shards=(16, *data.shape[1:]), compressors=compressors)
        t0 = time.perf_counter()
        a[...] = data
        t1 = time.perf_counter()
        back = a[...]
        t2 = time.perf_counter()
        assert np.array_equal(back, data)
        size = sum(f.stat().st_size for f in Path(tmp).rglob("*") if f.is_file())
    return t1 - t0, t2 - t1, size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    codecs = {"zstd": (ZstdCodec(level=3),), "zstd + crc32c": CHUNK_COMPRESSORS}
    arrays = {"segments": segment_maps(a.views), "direction": unit_directions(a.views)}
    times = {(name, c): [] for name in arrays for c in codecs}
    sizes = {}
    for _ in range(a.repeats):
        for name, data in arrays.items():
            for c, comp in codecs.items():
                w, r, sizes[name, c] = write_read(data, comp)
                times[name, c].append((w, r))
    print(f"machine: {machine_line(f'zarr {zarr.__version__}, numpy {np.__version__}')}")
    print(f"{a.views} views, median of {a.repeats} rounds, the codecs alternating\n")
    print("| array | shape | codec | write (ms) | read (ms) | on disk (MB) |")
    print("|---|---|---|---|---|---|")
    for name, data in arrays.items():
        med = {c: [statistics.median(t[i] for t in times[name, c]) for i in (0, 1)] for c in codecs}
        for c in codecs:
            w, r = med[c]
            print(f"| {name} | {data.shape} {data.dtype} | {c} | {1e3 * w:.0f} | {1e3 * r:.0f} | "
                  f"{sizes[name, c] / 1e6:.1f} |")
        (w0, r0), (w1, r1) = med["zstd"], med["zstd + crc32c"]
        print(f"| {name} | | ratio | {w1 / w0:.3f} | {r1 / r0:.3f} | |")


if __name__ == "__main__":
    main()
