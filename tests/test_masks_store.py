"""Group `masks`: layout, sharded concurrent writers, kill-and-resume, locks, determinism, bad input.

A synthetic nuScenes dataset (2 scans x 6 cameras = 12 views, 225 x 400 images) is calibrated once;
each test copies the store. Runs use 2-4 views per Zarr shard so the 12 views span several shards.
Two generators: `FakeGenerator` (a few nested rectangles from the image statistics, optional
per-view sleep) and the real SLIC generator through the `segprep masks` command line.
"""

import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import cli_process
import cv2
import numpy as np
import pytest
from shared import tree_digest
import zarr

from segprep.errors import InputError, SegprepWarning
from segprep.datasets.image_files import read_image
from segprep.masks.run import run_masks
from segprep.masks.store import load_view_masks, mask_bound, open_masks
from segprep.store import open_store
from segprep.store.sharded import AtomicLocalStore, Column, ShardedGroup, atomic_write
from segprep.store.summary import format_summary, store_summary

TESTS = Path(__file__).parent
VIEWS = 12


# ---- a deterministic stand-in for the SAM generator ---------------------------------------

@dataclass
class FakeSegmentMap:
    segments: np.ndarray
    iou: np.ndarray
    stability: np.ndarray
    area: np.ndarray
    box: np.ndarray
    point: np.ndarray
    timings: dict


class FakeGenerator:
    """1-4 nested rectangles, painted largest first; the count depends on the image."""

    name = "fake"
    checksums = {"encoder.onnx": "0" * 64}
    max_masks = 8

    def __init__(self, n=4, delay=0.0, too_many=False):
        self.parameters = {"n": n}
        self.delay, self.too_many = delay, too_many

    def __call__(self, image):
        if self.delay:
            time.sleep(self.delay)
        h, w = image.shape[:2]
        k = 9 if self.too_many else 1 + int(image[..., 1].mean() * 7) % self.parameters["n"]
        seg = np.zeros((h, w), np.uint16)
        boxes = []
        for i in range(k):
            x0, y0 = (i * w) // 10, (i * h) // 10
            seg[y0:, x0:] = i + 1
            boxes.append((x0, y0, w - 1, h - 1))
        box = np.array(boxes, np.int32).reshape(-1, 4)
        area = ((box[:, 2] - box[:, 0] + 1) * (box[:, 3] - box[:, 1] + 1)).astype(np.int64)
        return FakeSegmentMap(seg, np.linspace(0.9, 0.99, k, dtype=np.float32),
                              np.full(k, 0.97, np.float32), area, box,
                              (box[:, :2] + 0.5).astype(np.float32), {"encoder": 0.02, "decoder": 0.01, "post": 0.005})


def fake_main():
    """Subprocess entry: python -c '...fake_main()' STORE ROOT MODE K/N VIEWS_PER_SHARD (CLI-like exit codes)."""
    store, root, mode, shard, per_shard = sys.argv[1:6]
    k, n = (int(x) for x in shard.split("/"))
    try:
        run_masks(store, root, FakeGenerator(delay=float(os.environ.get("FAKE_DELAY", "0"))), mode=mode,
                  shard=(k, n), views_per_shard=int(per_shard))
    except InputError as e:
        print(f"error: {e.message}", file=sys.stderr)
        sys.exit(2)


def fake(store, root, mode="create", shard="0/1", per_shard=2, delay=0.0, wait=True):
    code = f"import sys; sys.path.insert(0, {str(TESTS)!r}); import test_masks_store as t; t.fake_main()"
    args = [sys.executable, "-c", code, str(store), str(root), mode, shard, str(per_shard)]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "FAKE_DELAY": str(delay)})
    return _finish(p) if wait else p


def cli(*args, env=None, wait=True):
    p = cli_process.start(["masks", *args], env={**os.environ, **(env or {})})
    return _finish(p) if wait else p


def slic(store, root, *extra, per_shard=2, env=None, wait=True):
    return cli("--dataset", "nuscenes", "--root", root, "--store", store, "--generator", "slic",
               "--views-per-shard", per_shard, *extra, env=env, wait=wait)


def _finish(p, timeout=60):
    out, err = p.communicate(timeout=timeout)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def digest(store: Path, group="masks") -> str:
    """sha256 over every file (relative path and bytes) of one group directory."""
    return tree_digest(Path(store) / group)


def temp_files(store: Path) -> list[Path]:
    return [p for p in (Path(store) / "masks").rglob("*") if ".segprep-tmp-" in p.name or p.suffix == ".partial"]


def wait_for(path: Path, proc, timeout=30.0):
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, f"process ended early: {proc.communicate()}"
        assert time.monotonic() - t0 < timeout, f"timed out waiting for {path}"
        time.sleep(0.01)


# ---- fixtures -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from segprep.synth import synthesize

    base = tmp_path_factory.mktemp("masks")
    root = synthesize("nuscenes", base / "ds", scans=2, image_scale=0.25)
    r = cli_process.run(["calib", "--dataset", "nuscenes", "--root", root, "--store", base / "calib.zarr"])
    assert r.returncode == 0, r.stderr
    return root, base / "calib.zarr"


@pytest.fixture
def store(dataset, tmp_path):
    shutil.copytree(dataset[1], tmp_path / "s.zarr")
    return tmp_path / "s.zarr"


@pytest.fixture
def root(dataset, tmp_path):
    return dataset[0]


@pytest.fixture
def own_root(dataset, tmp_path):
    """A private copy of the dataset, for tests that damage images."""
    shutil.copytree(dataset[0], tmp_path / "ds")
    return tmp_path / "ds"


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    """Masks of one uninterrupted single-process run per generator: digests of masks/."""
    root, calib = dataset
    base = tmp_path_factory.mktemp("reference")
    out = {}
    shutil.copytree(calib, base / "fake.zarr")
    run_masks(base / "fake.zarr", root, FakeGenerator(), views_per_shard=2)
    out["fake"] = digest(base / "fake.zarr")
    if _have_slic():
        shutil.copytree(calib, base / "slic.zarr")
        r = slic(base / "slic.zarr", root)
        assert r.returncode == 0, r.stderr
        out["slic"] = digest(base / "slic.zarr")
    return out


def _have_slic() -> bool:
    try:
        import segprep.masks.slic_generator  # noqa: F401
    except ImportError:
        return False
    return True


needs_slic = pytest.mark.skipif(not _have_slic(), reason="segprep.masks.slic_generator not available")


# ---- layout -------------------------------------------------------------------------------

def test_layout_schema_done_and_inspect(store, root):
    gen = FakeGenerator()
    summary = run_masks(store, root, gen, views_per_shard=4)
    assert summary["processed"] == VIEWS and summary["skipped"] == 0 and summary["shards_written"] == 3
    assert summary["done_in_store"] == VIEWS and summary["timings"]["encoder"] == pytest.approx(0.02 * VIEWS)
    g = open_store(store, dataset="nuscenes")  # the masks schema is checked on open
    m, views = g["masks"], g["views"]
    hw = views["hw"][...]
    H, W = hw.max(axis=0)
    kmax = 8
    shapes = {"segments": ((VIEWS, H, W), "uint16"), "iou": ((VIEWS, kmax), "float32"),
              "stability": ((VIEWS, kmax), "float32"), "area": ((VIEWS, kmax), "int64"),
              "box": ((VIEWS, kmax, 4), "int32"), "point": ((VIEWS, kmax, 2), "float32"),
              "count": ((VIEWS,), "int32"), "done": ((VIEWS,), "bool")}
    assert {n for n, (shape, dtype) in shapes.items() if m[n].chunks[0] == 4} == {"iou", "stability", "area", "point",
                                                                                "count", "done"}
    for name, (shape, dtype) in shapes.items():
        a = m[name]
        assert (a.shape, str(a.dtype)) == (shape, dtype), name
        small = np.dtype(dtype).itemsize * int(np.prod(shape[1:])) <= 64  # a view's row: one chunk per shard
        assert a.chunks == (4 if small else 1, *shape[1:]) and a.shards == (4, *shape[1:]), name
    attrs = dict(m.attrs)
    assert attrs["count"] == VIEWS and attrs["views_per_shard"] == 4 and attrs["kmax"] == kmax
    assert attrs["generator"] == "fake" and attrs["parameters"] == {"n": 4}
    assert attrs["checksums"] == gen.checksums and len(attrs["views_fingerprint"]) == 64
    assert m["done"][...].all()
    # one file per array and shard, not per view
    assert sorted(p.name for p in (store / "masks" / "count" / "c").iterdir()) == ["0", "1", "2"]
    # painted ids and records are what the generator returned, slots beyond count are fill values
    for i in range(VIEWS):
        want = gen(read_image(root / str(views["image"][i]), tuple(hw[i])))
        got = load_view_masks(m, i, tuple(hw[i]))
        k = len(want.area)
        assert m["count"][i] == k
        np.testing.assert_array_equal(got["segments"], want.segments)
        for name in ("iou", "stability", "area", "box", "point"):
            np.testing.assert_array_equal(got[name], getattr(want, name))
        assert np.isnan(m["iou"][i, k:]).all() and (m["area"][i, k:] == 0).all()
    text = format_summary(str(store), store_summary(g))
    assert "masks          12 rows  complete 12/12 (100.0 %)" in text
    r = cli_process.run(["inspect", store])
    assert r.returncode == 0 and "complete 12/12" in r.stdout


class MixedReader:
    """Two cameras of different image sizes (as KITTI sequences differ), PNG images written here."""

    name, version, split = "nuscenes", "v1.0-mini", "all"

    def __init__(self, root: Path):
        from segprep.datasets.records import Scan, ScanInfo, View
        from segprep.geometry import make_T

        self.root, self.Scan = root, Scan
        K = np.array([[100.0, 0, 50], [0, 100.0, 30], [0, 0, 1]])
        sizes = {"CAM_A": (60, 90), "CAM_B": (48, 120)}
        rng = np.random.default_rng(0)
        self.scans = []
        for s in range(2):
            views = []
            for cam, (h, w) in sizes.items():
                path = f"samples/{cam}/{s}.png"
                (root / path).parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(root / path), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
                views.append(View(camera=cam, image=path, hw=(h, w), K=K, T_lidar_cam=make_T(np.eye(3), [0, 0, 0]),
                                  T_lidar_cam_lidar_time=make_T(np.eye(3), [0, 0, 0]), t_cam_us=s, t_lidar_us=s))
            self.scans.append(ScanInfo(id=f"l{s}", token=f"t{s}", lidar=f"l{s}.bin", label=None, split="val",
                                       timestamp_us=s, views=tuple(views)))

    def verify(self, info):
        return 10


def test_per_view_image_size_is_respected(tmp_path):
    from segprep.store.calib import write_calibration

    reader = MixedReader(tmp_path / "ds")
    write_calibration(reader, tmp_path / "s.zarr", set(), {"labeled_fraction": None, "split_seed": 0,
                                                           "labeled_list": None}, check_points=False)
    gen = FakeGenerator()
    run_masks(tmp_path / "s.zarr", tmp_path / "ds", gen, views_per_shard=3)
    m = zarr.open_group(str(tmp_path / "s.zarr" / "masks"), mode="r")
    assert m["segments"].shape == (4, 60, 120)
    for i, (h, w) in enumerate([(60, 90), (48, 120)] * 2):
        seg = m["segments"][i]
        rgb = cv2.cvtColor(cv2.imread(str(tmp_path / "ds" / f"samples/{['CAM_A', 'CAM_B'][i % 2]}/{i // 2}.png")),
                           cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(seg[:h, :w], gen(rgb).segments)
        assert not seg[h:, :].any() and not seg[:, w:].any()


def test_a_masks_group_whose_arrays_do_not_fit_the_views_is_refused_and_a_corrupt_table_chunk_is_named(store, root):
    """An array shape its attributes and the views' image sizes do not give (segments smaller than the largest
    image) is refused when the store is opened; a corrupt chunk of a calib table is named, not blamed on the
    masks."""
    import json

    run_masks(store, root, FakeGenerator(), views_per_shard=2)
    open_store(store, reads=("masks",))
    meta = store / "masks" / "segments" / "zarr.json"
    doc = json.loads(meta.read_text())
    meta.write_text(json.dumps({**doc, "shape": [12, 100, 200]}))
    with pytest.raises(InputError, match=r"is \[12, 100, 200\], its group's attributes and the views' image sizes "
                                         r"give \[12, 225, 400\]") as e:
        open_store(store, reads=("masks",))
    assert e.value.path == str(store / "masks" / "segments")
    meta.write_text(json.dumps(doc))
    for table, array in (("views", "image"), ("scans", "timestamp_us")):
        chunk = store / table / array / "c" / "0"
        good = chunk.read_bytes()
        chunk.write_bytes(good[:-9])
        with pytest.raises(InputError, match=r"corrupt \(.*\): copy the store again, or rerun `segprep calib`") as e:
            open_store(store, reads=("masks",))
        assert e.value.path == str(chunk)
        chunk.write_bytes(good)


@needs_slic
def test_slic_masks_are_the_generators(store, root):
    from segprep.masks.slic_generator import SlicMaskGenerator

    gen = SlicMaskGenerator(n_segments=150, compactness=6.0, sigma=3.0)
    run_masks(store, root, gen, views_per_shard=4)
    g = open_store(store)
    m = g["masks"]
    assert m.attrs["generator"] == "slic" and m.attrs["kmax"] == mask_bound(gen) == 600
    for i in (0, 7):
        hw = tuple(g["views"]["hw"][i])
        want = gen(read_image(root / str(g["views"]["image"][i]), hw))
        got = load_view_masks(m, i, hw)
        np.testing.assert_array_equal(got["segments"], want.segments)
        np.testing.assert_array_equal(got["area"], want.area)
        assert m["count"][i] == len(want.area) > 20 and np.isnan(got["iou"]).all()


def test_generic_sharded_group(store):
    """The writer is not masks-specific: another group name, other columns, last shard partial."""
    cols = [Column("value", "float32", (3,), float("nan")), Column("n", "int16")]
    with ShardedGroup.open(store, "demo", cols, {"what": "test"}, views_per_shard=5) as g:
        assert g.n_shards == 3 and g.owned_shards() == [0, 1, 2] and list(g.shard_rows(2)) == [10, 11]
        for j in g.owned_shards():
            with g.claim(j):
                data = g.blank(j)
                r = g.shard_rows(j)
                data["value"][:] = np.arange(r.start, r.stop)[:, None]
                data["n"][:] = -1
                g.write(j, data)
        assert g.done().all()
    with ShardedGroup.open(store, "demo", cols, {"what": "test"}, views_per_shard=5, shard=(1, 2),
                           mode="resume") as g:
        assert g.owned_shards() == [1] and g.read(1)["value"][0, 0] == 5
    with pytest.warns(SegprepWarning, match=r"demo: --shard 3/4 owns none of its 3 Zarr shards \(5 views each\), so "
                                            r"this process has nothing to do; at most 3 processes get work"):
        ShardedGroup.open(store, "demo", cols, {"what": "test"}, shard=(3, 4), mode="resume").close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a process that owns a shard is not warned
        ShardedGroup.open(store, "demo", cols, {"what": "test"}, shard=(2, 4), mode="resume").close()
    with pytest.raises(InputError, match=r"was made with what=\"test\", this run has what=\"other\""):
        ShardedGroup.open(store, "demo", cols, {"what": "other"}, views_per_shard=5, mode="resume")
    open_store(store)  # a group without a schema file is left alone by the store check


def test_the_shard_loop_writes_finished_shards_keeps_views_done_meanwhile_and_leaves_held_shards(store):
    """compute_pending_shards (masks and rays): a failure at view 10 leaves shards 0 and 1 written and done, and
    the views shard 2 had finished (8, 9) written with their done flags; views another process finished after
    the plan was read are kept, not recomputed; a shard another process holds is left to it; the progress bar is
    advanced past every planned view."""
    from segprep.file_lock import FileLock
    from segprep.store.shard_job import compute_pending_shards
    from segprep.store.sharded import _lock_dir

    cols = [Column("value", "float32", (), float("nan"))]
    computed, dropped, ticked = [], [], []

    def fill(i, data, r):
        if i == 10:
            raise InputError(None, "view 10 is bad")
        computed.append(i)
        data["value"][r] = i

    def ticks(order):
        for i in order:
            ticked.append(i)
            yield i

    with ShardedGroup.open(store, "demo", cols, {}, views_per_shard=4) as g:
        plan = g.pending()
        with pytest.raises(InputError, match="view 10 is bad"):
            compute_pending_shards(g, plan, fill, discard=dropped.append)
        assert g.done().tolist() == [True] * 10 + [False] * 2
        assert np.array_equal(g.read(1)["value"], [4, 5, 6, 7]) and computed == list(range(10))
        assert np.array_equal(g.read(2)["value"], [8, 9, np.nan, np.nan], equal_nan=True)

    with ShardedGroup.open(store, "demo", cols, {}, mode="resume") as g:
        plan = g.pending()
        assert plan == ({2: [10, 11]}, 10)
        data = g.blank(2)
        data["value"][:] = -1
        with g.claim(2):
            g.write(2, data)  # another process finishes shard 2 after this one read its plan
        computed.clear()
        s = compute_pending_shards(g, plan, fill, progress=ticks, discard=dropped.append)
        assert (s.skipped, s.shards_written, s.held, computed) == (10 + 2, 0, [], [])
        assert dropped == [10, 11] and ticked == [10, 11]

    with ShardedGroup.open(store, "other", cols, {}, views_per_shard=4) as g:
        lock = FileLock(_lock_dir(store) / "other.shard-000001.lock")
        assert lock.acquire(exclusive=True, blocking=False)  # another process writes shard 1
        try:
            with pytest.warns(SegprepWarning, match="shard 1 .* is being written by"):
                s = compute_pending_shards(g, g.pending(), lambda i, data, r: computed.append(i), delay=0.01)
        finally:
            lock.release()
        assert (s.skipped, s.shards_written, s.held) == (0, 2, [1])
        assert g.done().tolist() == [True] * 4 + [False] * 4 + [True] * 4


def test_a_ctrl_c_while_the_previous_shard_is_written_waits_for_that_write(store, monkeypatch):
    """At most one write at a time: a Ctrl-C while the loop waits for shard 0's background write lets that write
    end before shard 1 (computed) is written; then the KeyboardInterrupt goes on."""
    from segprep.store.shard_job import compute_pending_shards

    cols = [Column("value", "float32", (), float("nan"))]
    writing, at_once = [], []
    write = ShardedGroup.write

    def slow_write(self, j, data, done=None):
        writing.append(j)
        at_once.append(len(writing))
        if j == 0:
            time.sleep(0.5)
            os.kill(os.getpid(), signal.SIGINT)  # the main thread waits for this write by now
            time.sleep(0.5)
        write(self, j, data, done)
        writing.remove(j)

    monkeypatch.setattr(ShardedGroup, "write", slow_write)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with ShardedGroup.open(store, "demo", cols, {}, views_per_shard=2) as g:
            with pytest.raises(KeyboardInterrupt):
                compute_pending_shards(g, g.pending(), lambda i, data, r: data["value"].__setitem__(r, i))
            assert g.done().tolist() == [True] * 4 + [False] * 8
    finally:
        signal.signal(signal.SIGINT, previous)
    assert at_once == [1, 1]


def test_a_view_undone_after_the_plan_was_read_stays_undone(store):
    """The plan (views not done) is read before a shard is claimed; another process (an --overwrite cut short) may
    clear a view's done flag meanwhile. The shard is written with the flags found at the claim plus the views
    computed: the cleared view is left for --resume, not marked done over its blank row."""
    from segprep.store.shard_job import compute_pending_shards

    cols = [Column("value", "float32", (), float("nan"))]
    with ShardedGroup.open(store, "demo", cols, {}, views_per_shard=4) as g:
        data = g.blank(0)
        data["value"][:3] = [0, 1, 2]
        with g.claim(0):
            g.write(0, data, done=np.array([True, True, True, False]))
    with ShardedGroup.open(store, "demo", cols, {}, mode="resume") as g:
        plan = g.pending()
        assert plan[0][0] == [3]
        data = g.refill(0, np.array([True, False, True, False]))  # another process clears view 1
        with g.claim(0):
            g.write(0, data, done=np.array([True, False, True, False]))
        compute_pending_shards(g, plan, lambda i, data, r: data["value"].__setitem__(r, i))
        assert g.done()[:4].tolist() == [True, False, True, True]
        assert np.array_equal(g.read(0)["value"], [0, np.nan, 2, 3], equal_nan=True)


def test_views_that_could_not_be_kept_are_a_warning_and_the_stop_stays_the_error(store, monkeypatch):
    """Ctrl-C in shard 0, whose finished views then fail to be written (disk full): the KeyboardInterrupt goes on
    (exit 130, not a disk error's 1), the failure is one warning line, the claim is released."""
    from segprep.store.shard_job import compute_pending_shards

    cols = [Column("value", "float32", (), float("nan"))]

    def fill(i, data, r):
        if i == 2:
            raise KeyboardInterrupt
        data["value"][r] = i

    def full_disk(self, j, data, done=None):
        raise OSError(28, "No space left on device", "shard-0")

    monkeypatch.setattr(ShardedGroup, "write", full_disk)
    with ShardedGroup.open(store, "demo", cols, {}, views_per_shard=4) as g:
        with pytest.warns(SegprepWarning, match=r"views finished of shard 0 were not kept \(OSError: .*shard-0"):
            with pytest.raises(KeyboardInterrupt):
                compute_pending_shards(g, g.pending(), fill)
        assert not g.done().any() and not g.shard_in_use(0)


def test_a_shard_the_disk_refused_is_the_error_told_and_no_later_shard_is_tried(store, monkeypatch):
    """The write of shard 0 fails (disk full) while shard 1 is computed: that error ends the job, and shard 1 is not
    written after it (its write would fail the same way and name another file)."""
    from segprep.store.shard_job import compute_pending_shards

    cols = [Column("value", "float32", (), float("nan"))]
    tried = []
    write = ShardedGroup.write

    def full_disk(self, j, data, done=None):
        tried.append(j)
        if j == 0:
            raise OSError(28, "No space left on device", "shard-0")
        write(self, j, data, done)

    monkeypatch.setattr(ShardedGroup, "write", full_disk)
    with ShardedGroup.open(store, "demo", cols, {}, views_per_shard=2) as g:
        with pytest.raises(OSError, match="shard-0"):
            compute_pending_shards(g, g.pending(), lambda i, data, r: data["value"].__setitem__(r, i))
        assert tried == [0] and not g.done().any()


# ---- concurrency, interruption, determinism --------------------------------------------------

def test_concurrent_shard_processes_equal_one_process_fake(store, root, reference):
    procs = [fake(store, root, shard=f"{k}/3", wait=False) for k in range(3)]
    for p in procs:
        r = _finish(p)
        assert r.returncode == 0, r.stderr
    assert digest(store) == reference["fake"] and not temp_files(store)


def test_a_reading_hold_blocks_replacing_the_group_and_never_fails_the_reader(store, root, tmp_path):
    """hold_for_reading (segprep train): an --overwrite is refused while it is held; no lock directory (a
    group never written) or a lock file that cannot be opened (read-only store) gives None, not an error."""
    from segprep.store.sharded import hold_for_reading

    assert hold_for_reading(store, "masks") is None and not (store / ".segprep").exists()  # nothing created
    run_masks(store, root, FakeGenerator(), views_per_shard=2)
    hold = hold_for_reading(store, "masks")
    assert hold is not None
    with pytest.raises(InputError, match="is in use by another segprep process"):
        run_masks(store, root, FakeGenerator(), views_per_shard=2, mode="overwrite")
    hold.release()
    run_masks(store, root, FakeGenerator(), views_per_shard=2, mode="overwrite")
    (store / ".segprep" / "locks" / "rays.use.lock").mkdir()  # cannot be opened as a file
    assert hold_for_reading(store, "rays") is None


def test_calib_overwrite_does_not_replace_a_store_in_use(store, root):
    """calib --overwrite replaces the whole store: refused (exit 2, store unchanged) while a masks / rays job or
    a train run holds one of its groups; done once they let go."""
    from segprep.store.sharded import hold_for_reading

    run_masks(store, root, FakeGenerator(), views_per_shard=2)
    before = digest(store)
    hold = hold_for_reading(store, "masks")
    calib = ("calib", "--dataset", "nuscenes", "--root", root, "--store", store, "--overwrite")
    try:
        r = cli_process.run(calib)
    finally:
        hold.release()
    assert r.returncode == 2 and r.stderr.splitlines() == [
        f"error: {store / 'masks'}: is in use by another segprep process (a masks / rays job writing it, or a train "
        "run reading it); not replacing the store (stop that job first)"], r.stderr
    assert digest(store) == before
    r = cli_process.run(calib)
    assert r.returncode == 0, r.stderr
    assert not (store / "masks").exists()


@needs_slic
def test_a_process_given_no_shard_says_so(store, root):
    """--shard 7/8 over 6 Zarr shards: exit 0 (a job array may be larger than the work), one warning line."""
    r = slic(store, root, "--shard", "7/8")
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip() == (f"warning: {store / 'masks'}: --shard 7/8 owns none of its 6 Zarr shards (2 views "
                                "each), so this process has nothing to do; at most 6 processes get work"), r.stderr
    assert "0 images processed, 0 skipped" in r.stdout


@needs_slic
def test_concurrent_shard_processes_equal_one_process_slic(store, root, reference):
    procs = [slic(store, root, "--shard", f"{k}/2", wait=False) for k in range(2)]
    results = [_finish(p) for p in procs]
    for r in results:
        assert r.returncode == 0, r.stderr
    assert "6 images processed" in results[0].stdout
    assert digest(store) == reference["slic"] and not temp_files(store)
    assert "complete 12/12" in format_summary(str(store), store_summary(open_store(store)))


def test_sigkill_mid_shard_then_resume_is_byte_identical_fake(store, root, reference):
    p = fake(store, root, delay=0.15, wait=False)
    wait_for(store / "masks" / "done" / "c" / "0", p)  # shard 0 is done, shard 1 is being computed
    time.sleep(0.05)
    assert p.poll() is None
    p.send_signal(signal.SIGKILL)
    p.wait()
    done = zarr.open_group(str(store / "masks"), mode="r")["done"][...]
    assert 2 <= done.sum() < VIEWS and done[:2].all()
    r = fake(store, root, mode="resume")
    assert r.returncode == 0, r.stderr
    assert digest(store) == reference["fake"] and not temp_files(store)


class StoppedAt(FakeGenerator):
    """A FakeGenerator that raises `stop` (as Ctrl-C or a stop signal would) on its call number `at`."""

    def __init__(self, at: int, stop: BaseException):
        super().__init__()
        self.calls, self.at, self.stop = 0, at, stop

    def __call__(self, image):
        self.calls += 1
        if self.calls == self.at:
            raise self.stop
        return super().__call__(image)


@pytest.mark.parametrize("stop", [KeyboardInterrupt(), "SIGTERM"])
def test_a_stop_mid_shard_keeps_the_views_that_shard_finished(store, root, tmp_path, stop):
    """Ctrl-C or a scheduler's SIGTERM while shard 1 (views 6-11) is computed: shard 0 and views 6-8 of shard 1
    are kept (done), --resume computes the other 3 only and gives the uninterrupted store."""
    from segprep.interrupts import Stopped

    shutil.copytree(store, tmp_path / "ref.zarr")
    run_masks(tmp_path / "ref.zarr", root, FakeGenerator(), views_per_shard=6)
    error = KeyboardInterrupt if stop != "SIGTERM" else Stopped
    with pytest.raises(error):
        run_masks(store, root, StoppedAt(10, stop if stop != "SIGTERM" else Stopped(signal.SIGTERM)),
                  views_per_shard=6)
    done = zarr.open_group(str(store / "masks"), mode="r")["done"][...]
    assert done.tolist() == [True] * 9 + [False] * 3
    assert not temp_files(store)
    s = run_masks(store, root, FakeGenerator(), mode="resume")
    assert (s["processed"], s["skipped"]) == (3, 9)
    assert digest(store) == digest(tmp_path / "ref.zarr")
    locks = list((store / ".segprep" / "locks").iterdir())
    assert len(locks) > 2 and [f for f in locks if f.stat().st_size] == []  # released: no stale holder named


@needs_slic
def test_sigkill_between_shards_then_resume_is_byte_identical_slic(store, root, reference):
    p = slic(store, root, env={"SEGPREP_MASKS_SHARD_DELAY": "0.3"}, wait=False)
    wait_for(store / "masks" / "done" / "c" / "1", p)
    p.send_signal(signal.SIGKILL)
    p.wait()
    done = zarr.open_group(str(store / "masks"), mode="r")["done"][...]
    assert 4 <= done.sum() < VIEWS
    r = slic(store, root, "--resume")
    assert r.returncode == 0, r.stderr
    assert f"{VIEWS - done.sum()} images processed, {done.sum()} skipped" in r.stdout
    assert digest(store) == reference["slic"] and not temp_files(store)


def test_two_writers_of_one_shard_share_its_shards(store, root, reference):
    """A second process with the same --shard (or a --resume beside a running job) leaves each shard the other
    is writing to it, with a warning, and goes on: neither ends the other's job, and no shard is written twice."""
    a = fake(store, root, mode="resume", shard="0/2", delay=1.0, wait=False)  # b starts within its 6 s (under load)
    wait_for(store / "masks" / "zarr.json", a)
    b = fake(store, root, mode="resume", shard="0/2", delay=0.05, wait=False)
    ra, rb = _finish(a), _finish(b)
    assert (ra.returncode, rb.returncode) == (0, 0), (ra.stderr, rb.stderr)
    assert "is being written by pid" in ra.stderr + rb.stderr and "Traceback" not in ra.stderr + rb.stderr
    assert zarr.open_group(str(store / "masks"), mode="r")["done"][...].reshape(-1, 2)[0::2].all()  # 0/2: done
    assert fake(store, root, mode="resume", shard="1/2").returncode == 0
    assert digest(store) == reference["fake"] and not temp_files(store)


def test_stale_temp_files_of_a_killed_write_are_removed(store, root, reference):
    run_masks(store, root, FakeGenerator(), views_per_shard=2)
    m = zarr.open_group(str(store / "masks"), mode="r+")
    m["done"][2:4] = False  # shard 1 "was being written" when the process died ...
    stale = store / "masks" / "segments" / "c" / "1" / "0" / ".0.segprep-tmp-123-deadbeef"
    stale.write_bytes(b"half a shard")  # ... in the middle of writing its segments file
    run_masks(store, root, FakeGenerator(), views_per_shard=2, mode="resume")
    assert not stale.exists() and digest(store) == reference["fake"]


def test_atomic_write_keeps_the_old_file_when_interrupted(tmp_path, monkeypatch):
    target = tmp_path / "c" / "0"
    atomic_write(target, b"old")

    def killed(*a):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, b"new" * 1000)
    assert target.read_bytes() == b"old" and list(target.parent.iterdir()) == [target]
    # the zarr store class routes every write through atomic_write
    monkeypatch.undo()
    calls = []
    monkeypatch.setattr("segprep.store.sharded.atomic_write", lambda *a, **k: calls.append(a[0]))
    zarr.open_group(store=AtomicLocalStore(tmp_path / "z"), mode="w", zarr_format=3)
    assert calls == [tmp_path / "z" / "zarr.json"]


# ---- modes and refusals ---------------------------------------------------------------------

def test_existing_group_needs_resume_or_overwrite(store, root, reference):
    run_masks(store, root, FakeGenerator(), views_per_shard=2)
    with pytest.raises(InputError, match="already exists \\(use --resume to continue it, or --overwrite"):
        run_masks(store, root, FakeGenerator(), views_per_shard=2)
    with pytest.raises(InputError, match="already holds finished views of --shard 1/2"):
        run_masks(store, root, FakeGenerator(), views_per_shard=2, shard=(1, 2))
    s = run_masks(store, root, FakeGenerator(), views_per_shard=2, mode="resume")
    assert (s["processed"], s["skipped"]) == (0, VIEWS)
    assert digest(store) == reference["fake"]
    views, scans = digest(store, "views"), digest(store, "scans")
    run_masks(store, root, FakeGenerator(n=2), views_per_shard=2, mode="overwrite")
    assert open_store(store)["masks"].attrs["parameters"] == {"n": 2}
    assert (digest(store, "views"), digest(store, "scans")) == (views, scans)
    # a shard process with --overwrite recomputes its own shards and keeps the others'
    s = run_masks(store, root, FakeGenerator(n=2), views_per_shard=2, mode="overwrite", shard=(0, 3))
    assert s["processed"] == 4 and open_store(store)["masks"]["done"][...].all()


def test_overwrite_waits_for_no_one_and_refuses_a_group_in_use(store, root):
    run_masks(store, root, FakeGenerator(), views_per_shard=2)
    with open_masks(store, open_store(store), FakeGenerator(), mode="resume", views_per_shard=2):  # a running writer
        with pytest.raises(InputError, match="is in use by another segprep process .*; not replacing it"):
            run_masks(store, root, FakeGenerator(n=2), views_per_shard=2, mode="overwrite")
    assert open_store(store)["masks"].attrs["parameters"] == {"n": 4}


def test_a_store_replaced_while_the_job_reads_it_is_refused_before_anything_is_written(store, root, monkeypatch,
                                                                                        tmp_path):
    """A `calib --overwrite` that lands while masks checks its images (on nuScenes: minutes of stats), before the
    group's lock keeps it off: the job read the old store's views and would write their masks into the new store
    as if they were its own. It is refused, naming the store, and nothing is written into the new one."""
    import segprep.masks.run as masks_run

    real = masks_run._check_images_exist
    other = tmp_path / "other.zarr"
    shutil.copytree(store, other)

    def check_then_replace(*args, **kwargs):  # the swap of `calib --overwrite`: another directory at the path
        real(*args, **kwargs)
        os.rename(store, tmp_path / "old.zarr")
        os.rename(other, store)

    monkeypatch.setattr(masks_run, "_check_images_exist", check_then_replace)
    before = tree_digest(other)
    with pytest.raises(InputError, match=r"s.zarr: was replaced \(a `segprep calib --overwrite`\?\) while this job "
                                         r"read it, before it began to write: rerun the job on the new store"):
        run_masks(store, root, FakeGenerator(), views_per_shard=2)
    monkeypatch.undo()
    assert tree_digest(store) == before and not (store / "masks").exists()
    run_masks(store, root, FakeGenerator(), views_per_shard=2)  # the rerun
    assert open_store(store)["masks"]["done"][...].all()


def test_resume_with_other_parameters_is_refused(store, root):
    run_masks(store, root, FakeGenerator(), views_per_shard=2)
    before = digest(store)
    with pytest.raises(InputError, match=r"masks: was made with n=4, this run has n=3; run with the same parameters"):
        run_masks(store, root, FakeGenerator(n=3), views_per_shard=2, mode="resume")
    with pytest.raises(InputError, match=r"was made with views_per_shard=2, this run has views_per_shard=4"):
        run_masks(store, root, FakeGenerator(), views_per_shard=4, mode="resume")
    assert digest(store) == before


@needs_slic
def test_cli_resume_with_other_parameters_and_existing_group(store, root):
    assert slic(store, root).returncode == 0
    r = slic(store, root, "--resume", "--slic-n-segments", "100")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        (f"error: {store / 'masks'}: was made with n_segments=150, this run has n_segments=100; run with the same "
         "parameters to continue it, or use --overwrite to recompute it")]
    r = slic(store, root)
    assert r.returncode == 2 and "use --resume to continue it, or --overwrite" in r.stderr
    r = cli("--dataset", "nuscenes", "--root", root, "--store", store, "--generator", "slic", "--resume")
    assert r.returncode == 0 and "0 images processed, 12 skipped" in r.stdout  # the group's views per shard
    r = slic(store, root, "--resume", "--overwrite")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    r = slic(store, root, "--resume", "--provider", "cuda")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "error: python -m segprep masks: Invalid value: --provider cuda is for --generator sam; slic runs on the CPU "
        "(see `python -m segprep masks --help`)"], r.stderr
    # an option of the other generator, which it would ignore, is refused
    for extra, line in ((("--points-per-side", 8), "--points-per-side is for --generator sam"),
                        (("--min-mask-region-area", 10), "--min-mask-region-area is for --generator sam")):
        r = slic(store, root, "--resume", *extra)
        assert r.returncode == 2 and r.stderr.strip().splitlines() == [
            f"error: python -m segprep masks: Invalid value: {line} (see `python -m segprep masks --help`)"], r.stderr
    r = cli("--dataset", "nuscenes", "--root", root, "--store", store, "--model", store, "--slic-sigma", 2)
    assert r.returncode == 2 and "--slic-sigma is for --generator slic" in r.stderr and len(r.stderr.splitlines()) == 1
    r = slic(store, root, "--overwrite", "--slic-n-segments", 100000)
    assert r.returncode == 2 and "(use a smaller --slic-n-segments)" in r.stderr


def test_too_many_masks_is_a_bug(store, root):
    with pytest.raises(RuntimeError, match="9 masks, more than the bound kmax=8"):
        run_masks(store, root, FakeGenerator(too_many=True), views_per_shard=2)
    assert not open_store(store)["masks"]["done"][...].any()


# ---- bad input: one line, exit 2, nothing written for that view ------------------------------

def _damage(root: Path, store: Path, i: int, how: str) -> Path:
    image = root / str(open_store(store)["views"]["image"][i])
    data = image.read_bytes()
    if how == "missing":
        image.unlink()
    elif how == "truncated":
        image.write_bytes(data[: len(data) // 2])
    elif how == "garbage":
        image.write_bytes(b"not an image at all" * 10)
    elif how == "png garbage":  # PNG signature and end intact, the chunks between random: OpenCV logs a warning
        ok, png = cv2.imencode(".png", np.zeros((45, 80, 3), np.uint8))
        body = np.random.default_rng(1).integers(0, 256, len(png) - 60, dtype=np.uint8).tobytes()
        image.write_bytes(png.tobytes()[:40] + body + png.tobytes()[-20:])
    elif how == "resized":
        cv2.imwrite(str(image), cv2.resize(cv2.imread(str(image)), (123, 45)))
    elif how == "directory":
        image.unlink()
        image.mkdir()
    elif how == "empty":
        image.write_bytes(b"")
    return image


@pytest.mark.parametrize("how, problem", [
    ("missing", "image not found"),
    ("directory", "is a directory, not a file"),
    ("truncated", "truncated JPEG (no end-of-image marker)"),
    ("garbage", "cannot decode the image (corrupt, or not an image)"),
    ("png garbage", "cannot decode the image (corrupt, or not an image)"),
    ("empty", "empty image file (0 bytes)"),  # was OpenCV's assertion, on two lines, found at its shard
    ("resized", "image is 123x45 (WxH), the store's views table says 400x225 (images changed since calib?)"),
])
def test_bad_image_is_one_line_and_keeps_earlier_shards(store, own_root, how, problem):
    image = _damage(own_root, store, 5, how)
    if _have_slic():
        r = slic(store, own_root)
    else:
        r = fake(store, own_root)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [f"error: {image}: {problem}"]
    if how in ("missing", "directory", "empty"):  # found before anything is written
        assert not (store / "masks").exists()
    else:
        done = open_store(store)["masks"]["done"][...]
        assert done[:5].all() and not done[5:].any()  # shards 0, 1 written, and view 4 of shard 2 (4, 5)
        assert not temp_files(store)


def test_an_image_emptied_during_the_job_is_named(tmp_path):
    path = tmp_path / "a.jpg"
    path.write_bytes(b"")
    with pytest.raises(InputError, match=r"a.jpg: empty image file \(0 bytes\)"):
        read_image(path, (10, 20))


def test_truncated_png_is_refused(tmp_path):
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), np.zeros((10, 20, 3), np.uint8))
    assert read_image(path, (10, 20)).shape == (10, 20, 3)
    path.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(InputError, match="truncated PNG"):
        read_image(path, (10, 20))


@needs_slic
def test_bad_store_is_one_line(store, root, tmp_path):
    r = slic(tmp_path / "none.zarr", root)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'none.zarr'}: no segprep store here (run `segprep calib` first)"]
    r = cli("--dataset", "semantickitti", "--root", root, "--store", store, "--generator", "slic")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"error: {store}: store holds dataset 'nuscenes', not 'semantickitti'"]
    assert not (store / "masks").exists()
