"""Training data: labeled and unlabeled scans streamed from the dataset reader, rays and segment ids from the store.

No image is ever read at train time: camera knowledge arrives through the store (group `rays`:
origins, directions, segment ids; group `masks`: segment maps, for the perspective mode; group
`views`: K and the camera-to-LiDAR transforms).

Items (one scan each):
- labeled: the scan's points and training labels (train scans in the labeled subset);
- unlabeled: the scan's points (labels all ignore) and, per mode,
  * nerf / no-sam: for every view of the scan the stored rays (origin, direction, segment id, the
    ray's (u, v), and the view's store row as its view id);
  * perspective: every projection of a point into a view's segment map: (point, view, segment)
    (segment 0 = no mask is dropped), computed from the points before augmentation with views/K and
    inv(views/T_lidar_cam) (config `perspective_transform`: or the plain rig transform
    views/T_lidar_cam_lidar_time). A point projects when it lies in front of the camera (z > 1e-6 m) and
    its pixel (floor(u), floor(v)) is inside the image.

Augmentation: segprep.train.augment (points and ray origins alike; directions re-normalised). Every item
draws its randomness from np.random.default_rng([seed, epoch, kind, slot]) where slot is its position
in the epoch's sequence of its pool, so an item is the same whatever the worker, the process count
layout or a resume.

Sampling (`MixedBatchSampler`): every batch holds `batch_labeled` labeled and `batch_unlabeled`
unlabeled scans per process. An epoch is the number of steps that visits the larger pool once across
all processes; each pool's sequence is a concatenation of seeded permutations (the smaller pool
cycles), sharded DistributedSampler-style: at step s process r takes elements
[(s W + r) B, (s W + r + 1) B) of it. The sampler is stateless but for (epoch, start step), which the
checkpoint records.

Collation concatenates (no padding): points (N, 5) [batch, x, y, z, intensity] with labeled scans
first, rays and projections concatenated with the batch index of their scan.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from segprep.errors import CarriedInputError, InputError
from segprep.interrupts import STOP_SIGNALS
from segprep.labels import IGNORE
from segprep.train.augment import augmentation, transform_rays
from segprep.train.config import TrainConfig
from segprep.train.index import DataIndex

__all__ = [
    "Batch",
    "ItemKey",
    "MixedBatchSampler",
    "ScanDataset",
    "collate",
    "dead_worker_error",
    "make_loader",
]

LABELED, UNLABELED = 0, 1


# ---- items ------------------------------------------------------------------------------------

ItemKey = tuple  # (kind, store scan row, epoch, slot)


@dataclass
class Item:
    kind: int
    row: int
    points: np.ndarray  # (N, 4) float32, augmented
    labels: np.ndarray  # (N,) int64, IGNORE where unlabeled
    ray_origin: np.ndarray | None = None  # (R, 3) float64
    ray_direction: np.ndarray | None = None  # (R, 3) float64
    ray_view: np.ndarray | None = None  # (R,) int64 store view row
    ray_segment: np.ndarray | None = None  # (R,) int64
    proj_point: np.ndarray | None = None  # (Q,) int64 row into points
    proj_view: np.ndarray | None = None
    proj_segment: np.ndarray | None = None
    lidar_point: np.ndarray | None = None  # (L,) int64 rows into points: labeled points for LiDAR rays
    lidar_origin: np.ndarray | None = None  # (3,) float64 the LiDAR's position in the augmented frame


class ScanDataset(torch.utils.data.Dataset):
    """Map-style dataset indexed by ItemKey (kind, scan row, epoch, slot); see the module doc."""

    def __init__(self, cfg: TrainConfig, index: DataIndex):
        self.cfg = cfg
        self.index = index
        self._store = None
        self._ray_arrays = None  # rays/{RAY_COLUMNS} of self.store

    def __len__(self) -> int:  # keys are not integers; the sampler defines the order
        return len(self.index.labeled) + len(self.index.unlabeled)

    @property
    def reader(self):
        return self.index.reader

    @property
    def store(self):  # lazily per process: zarr groups are not shared across workers
        if self._store is None:
            from segprep.store import open_store

            self._store = open_store(self.index.store, dataset=self.index.dataset, reads=())  # checked by build_index
        return self._store

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_store"] = state["_ray_arrays"] = None
        return state

    def __getitem__(self, key: ItemKey) -> Item:
        kind, row, epoch, slot = (int(x) for x in key)
        cfg = self.cfg
        rng = np.random.default_rng([int(cfg.seed), epoch, kind, slot])
        info = self.index.infos[row]
        scan = self.reader.load(info)
        points = np.asarray(scan.points, dtype=np.float32)
        if kind == LABELED:
            labels = np.asarray(scan.labels, dtype=np.int64)
        else:
            labels = np.full(len(points), IGNORE, dtype=np.int64)
        if cfg.max_points is not None and len(points) > cfg.max_points:
            keep = np.sort(rng.choice(len(points), size=int(cfg.max_points), replace=False))
            points, labels = points[keep], labels[keep]
        item = Item(kind, row, points, labels)
        if kind == UNLABELED and cfg.uses_rays:
            self._rays(item, rng)
        if kind == UNLABELED and cfg.mode == "perspective":
            self._project(item)
        if kind == LABELED and cfg.lidar_rays:
            valid = np.flatnonzero(labels != IGNORE)
            pick = rng.choice(len(valid), size=min(int(cfg.lidar_rays), len(valid)), replace=False)
            item.lidar_point, item.lidar_origin = np.sort(valid[pick]), np.zeros(3)
        A, t = augmentation(rng, cfg)
        if cfg.augment:
            if item.lidar_origin is not None:
                item.lidar_origin = t.astype(np.float64)
            xyz = points[:, :3].astype(np.float64) @ A.T + t
            item.points = np.concatenate([xyz.astype(np.float32), points[:, 3:4]], axis=1)
            if item.ray_origin is not None:
                item.ray_origin, item.ray_direction = transform_rays(A, t, item.ray_origin, item.ray_direction)
        return item

    def _rays(self, item: Item, rng: np.random.Generator) -> None:
        from segprep.rays.store import RAY_COLUMNS, load_views_rays

        if self._ray_arrays is None:  # opened once per process (each open reads the array's metadata)
            rays = self.store["rays"]
            self._ray_arrays = {name: rays[name] for name in RAY_COLUMNS if name != "uv"}  # pixels: no training input
        o, d, v, s = [], [], [], []
        views = self.index.views_of[item.row]
        for view, b in zip(views, load_views_rays(self._ray_arrays, views, uv=False)):
            n = len(b.directions)
            sel = slice(None)
            if self.cfg.rays_per_view is not None and n > self.cfg.rays_per_view:
                sel = np.sort(rng.choice(n, size=int(self.cfg.rays_per_view), replace=False))
                n = len(sel)
            o.append(np.broadcast_to(np.asarray(b.origin, dtype=np.float64), (n, 3)))
            d.append(np.asarray(b.directions, dtype=np.float64)[sel])
            v.append(np.full(n, view, dtype=np.int64))
            s.append(np.asarray(b.segment, dtype=np.int64)[sel])
        item.ray_origin = np.concatenate(o) if o else np.zeros((0, 3))
        item.ray_direction = np.concatenate(d) if d else np.zeros((0, 3))
        item.ray_view = np.concatenate(v) if v else np.zeros(0, np.int64)
        item.ray_segment = np.concatenate(s) if s else np.zeros(0, np.int64)

    def _project(self, item: Item) -> None:
        from segprep.masks.store import read_segments

        masks = self.store["masks"]
        xyz = item.points[:, :3].astype(np.float64)
        pp, pv, ps = [], [], []
        for view in self.index.views_of[item.row]:
            pt, seg = point_segments(xyz, self.index.K[view], self.index.T_lidar_cam[view], tuple(self.index.hw[view]),
                                     lambda h, w, view=view: read_segments(masks, view, (h, w)))
            pp.append(pt)
            pv.append(np.full(len(pt), view, dtype=np.int64))
            ps.append(seg)
        item.proj_point = np.concatenate(pp) if pp else np.zeros(0, np.int64)
        item.proj_view = np.concatenate(pv) if pv else np.zeros(0, np.int64)
        item.proj_segment = np.concatenate(ps) if ps else np.zeros(0, np.int64)


def point_segments(xyz: np.ndarray, K: np.ndarray, T_lidar_cam: np.ndarray, hw: tuple[int, int], read_segments):
    """Points (N, 3) -> (point rows, segment ids) of those projecting into a mask segment (id > 0):
    in front of the camera (z > 1e-6 m), pixel (floor(u), floor(v)) inside the (H, W) image. `read_segments(H, W)`
    returns the view's (H, W) segment map."""
    Tinv = np.linalg.inv(T_lidar_cam)
    xc = xyz @ Tinv[:3, :3].T + Tinv[:3, 3]
    front = xc[:, 2] > 1e-6
    rows = np.flatnonzero(front)
    uvw = xc[rows] @ K.T
    u = np.floor(uvw[:, 0] / uvw[:, 2])
    v = np.floor(uvw[:, 1] / uvw[:, 2])
    h, w = int(hw[0]), int(hw[1])
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    rows, u, v = rows[inside], u[inside].astype(np.int64), v[inside].astype(np.int64)
    if not len(rows):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    seg = read_segments(h, w)[v, u].astype(np.int64)
    has = seg > 0
    return rows[has].astype(np.int64), seg[has]


# ---- batches ----------------------------------------------------------------------------------

@dataclass
class Batch:
    points: torch.Tensor  # (N, 5) float32: batch, x, y, z, intensity
    labels: torch.Tensor  # (N,) int64, IGNORE on unlabeled scans
    batch_size: int
    num_labeled: int  # scans 0 .. num_labeled - 1 are labeled
    ray_origin: torch.Tensor  # (R, 3) float64
    ray_direction: torch.Tensor  # (R, 3) float64
    ray_batch: torch.Tensor  # (R,) int64
    # (R,) int64 image of the ray in the batch: one id per (item, store view), so that a scan drawn twice into
    # a batch (pools that wrap around at an epoch's end) gives two images, not one image's segments pooled
    ray_image: torch.Tensor
    ray_segment: torch.Tensor  # (R,) int64
    proj_point: torch.Tensor  # (Q,) int64 row into points
    proj_image: torch.Tensor  # (Q,) int64 as ray_image
    proj_segment: torch.Tensor
    lidar_point: torch.Tensor  # (L,) int64 row into points (config lidar_rays)
    lidar_origin: torch.Tensor  # (L, 3) float64 origin of each of those rays

    _TENSORS = ("points", "labels", "ray_origin", "ray_direction", "ray_batch", "ray_image", "ray_segment",
                "proj_point", "proj_image", "proj_segment", "lidar_point", "lidar_origin")

    def to(self, device, non_blocking: bool = False) -> Batch:
        kw = {n: getattr(self, n).to(device, non_blocking=non_blocking) for n in self._TENSORS}
        return Batch(batch_size=self.batch_size, num_labeled=self.num_labeled, **kw)

    def pin_memory(self) -> Batch:
        for n in self._TENSORS:
            setattr(self, n, getattr(self, n).pin_memory())
        return self

    @property
    def point_batch(self) -> torch.Tensor:
        return self.points[:, 0].long()


def collate(items: list[Item]) -> Batch:
    """Concatenate items (labeled first, as the sampler orders them) with batch indices."""
    pts, lab, o, d, rb, rv, rs, qp, qv, qs, lp, lo = ([] for _ in range(12))
    offset = images = 0
    for b, it in enumerate(items):
        n = len(it.points)
        pts.append(np.concatenate([np.full((n, 1), b, np.float32), it.points], axis=1))
        lab.append(it.labels)
        views = [v for v in (it.ray_view, it.proj_view) if v is not None]
        views = np.unique(np.concatenate(views)) if views else np.zeros(0, np.int64)  # the item's store view rows
        if it.ray_origin is not None:
            r = len(it.ray_origin)
            o.append(it.ray_origin)
            d.append(it.ray_direction)
            rb.append(np.full(r, b, np.int64))
            rv.append(images + np.searchsorted(views, it.ray_view))
            rs.append(it.ray_segment)
        if it.proj_point is not None:
            qp.append(it.proj_point + offset)
            qv.append(images + np.searchsorted(views, it.proj_view))
            qs.append(it.proj_segment)
        if it.lidar_point is not None:
            lp.append(it.lidar_point + offset)
            lo.append(np.broadcast_to(it.lidar_origin, (len(it.lidar_point), 3)))
        offset += n
        images += len(views)

    def cat(parts, shape, dtype):
        return torch.from_numpy(np.ascontiguousarray(np.concatenate(parts) if parts else np.zeros(shape, dtype)))

    return Batch(
        points=cat(pts, (0, 5), np.float32), labels=cat(lab, (0,), np.int64), batch_size=len(items),
        num_labeled=sum(1 for it in items if it.kind == LABELED),
        ray_origin=cat(o, (0, 3), np.float64), ray_direction=cat(d, (0, 3), np.float64),
        ray_batch=cat(rb, (0,), np.int64), ray_image=cat(rv, (0,), np.int64), ray_segment=cat(rs, (0,), np.int64),
        proj_point=cat(qp, (0,), np.int64), proj_image=cat(qv, (0,), np.int64),
        proj_segment=cat(qs, (0,), np.int64), lidar_point=cat(lp, (0,), np.int64),
        lidar_origin=cat(lo, (0, 3), np.float64))


# ---- sampling ---------------------------------------------------------------------------------

class MixedBatchSampler:
    """Batches of ItemKeys: `batch_labeled` labeled then `batch_unlabeled` unlabeled per process.

    Deterministic in (seed, epoch, step, rank, world size); `set_epoch(epoch, start_step)` positions it
    (a resumed run starts mid-epoch)."""

    def __init__(self, labeled: list[int], unlabeled: list[int], batch_labeled: int, batch_unlabeled: int,
                 seed: int, rank: int = 0, world_size: int = 1):
        self.pools = {LABELED: list(labeled), UNLABELED: list(unlabeled)}
        self.batch = {LABELED: int(batch_labeled), UNLABELED: int(batch_unlabeled) if unlabeled else 0}
        self.seed, self.rank, self.world_size = int(seed), int(rank), int(world_size)
        steps = [math.ceil(len(self.pools[k]) / (self.batch[k] * self.world_size))
                 for k in (LABELED, UNLABELED) if self.batch[k] > 0]
        self.steps_per_epoch = max(steps)
        self.epoch, self.start_step = 0, 0
        self._cache = {}

    def set_epoch(self, epoch: int, start_step: int = 0) -> None:
        self.epoch, self.start_step = int(epoch), int(start_step)

    def sequence(self, kind: int, epoch: int) -> np.ndarray:
        """The epoch's sequence of pool positions for `kind`, length steps * B * W (permutations, cycled)."""
        key = (kind, epoch)
        if any(k[1] != epoch for k in self._cache):
            self._cache = {}
        if key not in self._cache:
            n = len(self.pools[kind])
            need = self.steps_per_epoch * self.batch[kind] * self.world_size
            parts, rep = [], 0
            while sum(len(p) for p in parts) < need:
                parts.append(np.random.default_rng([self.seed, epoch, kind, rep, 7919]).permutation(n))
                rep += 1
            self._cache[key] = np.concatenate(parts)[:need] if parts else np.zeros(0, np.int64)
        return self._cache[key]

    def batch_keys(self, epoch: int, step: int) -> list[ItemKey]:
        keys = []
        for kind in (LABELED, UNLABELED):
            B = self.batch[kind]
            if B == 0:
                continue
            seq = self.sequence(kind, epoch)
            start = (step * self.world_size + self.rank) * B
            for slot in range(start, start + B):
                keys.append((kind, self.pools[kind][int(seq[slot])], epoch, slot))
        return keys

    def __iter__(self):
        for step in range(self.start_step, self.steps_per_epoch):
            yield self.batch_keys(self.epoch, step)

    def __len__(self) -> int:
        return self.steps_per_epoch - self.start_step

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "start_step": self.start_step, "seed": self.seed,
                "world_size": self.world_size, "labeled": self.pools[LABELED], "unlabeled": self.pools[UNLABELED],
                "batch_labeled": self.batch[LABELED], "batch_unlabeled": self.batch[UNLABELED]}

    def check_state(self, state: dict, where: Path | None = None) -> None:
        """Refuse to resume with another subset, batch layout or process count (InputError naming `where`, the
        checkpoint)."""
        mine = self.state_dict()
        for k in ("seed", "world_size", "labeled", "unlabeled", "batch_labeled", "batch_unlabeled"):
            if state.get(k) != mine[k]:
                what = {"world_size": "number of processes", "labeled": "labeled subset",
                        "unlabeled": "unlabeled pool"}.get(k, k)
                n = state.get(k)
                hint = (f": resume it with {n} process{'' if n == 1 else 'es'} in all (torchrun --nnodes x "
                        "--nproc_per_node; 1: without torchrun)" if k == "world_size" else "")
                raise InputError(where, f"cannot resume exactly: the {what} differs from the checkpoint's "
                                       f"({state.get(k)!r} there, {mine[k]!r} now){hint}")


def _worker_init(_):
    torch.set_num_threads(1)
    for signum in STOP_SIGNALS:  # a scheduler signals the whole process group: the main process decides
        signal.signal(signum, signal.SIG_IGN)


class _CarryInputErrors(torch.utils.data.Dataset):
    """A worker's view of `dataset`: an InputError comes back as a CarriedInputError item."""

    def __init__(self, dataset: ScanDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: ItemKey) -> Item | CarriedInputError:
        try:
            return self.dataset[key]
        except InputError as e:
            return CarriedInputError(e)


def _collate_or_carry(items: list) -> Batch | CarriedInputError:
    return next((x for x in items if isinstance(x, CarriedInputError)), None) or collate(items)


def make_loader(dataset: ScanDataset, sampler: MixedBatchSampler, workers: int, pin_memory: bool = False,
                prefetch_factor: int = 2):
    """Batches of `sampler`'s keys; with workers, a batch whose item met bad input is a CarriedInputError
    (raise its .error() in the main process)."""
    if workers <= 0:
        return torch.utils.data.DataLoader(dataset, batch_sampler=sampler, collate_fn=collate,
                                           pin_memory=pin_memory)
    # Workers leave the stop signals to the main process, and fork on Linux (Python 3.14 defaults to
    # forkserver, whose server a group SIGTERM would kill); they start once, at the first epoch.
    return torch.utils.data.DataLoader(_CarryInputErrors(dataset), batch_sampler=sampler,
                                       collate_fn=_collate_or_carry, num_workers=int(workers), pin_memory=pin_memory,
                                       persistent_workers=True, prefetch_factor=int(prefetch_factor),
                                       worker_init_fn=_worker_init,
                                       multiprocessing_context="fork" if sys.platform.startswith("linux") else None)


def dead_worker_error(loader, wait_s: float = 2.0) -> RuntimeError | None:
    """An error in torch's words for a worker of `make_loader`'s `loader` that died, waiting up to `wait_s`
    for one to be reaped; None while every worker lives on. Called after receiving from the workers failed
    (connection reset, EOF): a worker killed mid-transfer closes its sockets before the kernel lets it be
    reaped, so torch's own check on that failure can still find it alive."""
    batches = getattr(loader, "_iterator", None)  # persistent workers: torch keeps their one iterator
    workers = getattr(batches, "_workers", [])  # torch's multiprocessing iterator; none with workers=0
    deadline = time.monotonic() + wait_s
    while workers:
        dead = next((w for w in workers if w.exitcode not in (None, 0)), None)
        if dead is not None:
            how = (f"is killed by signal: {signal.strsignal(-dead.exitcode)}." if dead.exitcode < 0
                   else f"exited unexpectedly with exit code {dead.exitcode}.")
            return RuntimeError(f"DataLoader worker (pid {dead.pid}) {how}")
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.01)
    return None
