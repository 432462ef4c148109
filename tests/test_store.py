"""The store contract: calib tables, schema checks on open, atomic and deterministic writes."""

import hashlib
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from segprep.datasets.records import Scan, ScanInfo, View
from segprep.errors import InputError, SegprepWarning
from segprep.geometry import make_T, rot_z
from segprep.store import open_store
from segprep.store.calib import write_calibration
from segprep.store.summary import format_summary, store_summary

PARAMS = {"labeled_fraction": None, "split_seed": 0, "labeled_list": None}
# FakeReader's scan lidar0 is a train scan without labels on purpose (has_labels False): told, as it should be
pytestmark = pytest.mark.filterwarnings("ignore:.*1 of 2 train scans have no label file")


class FakeReader:
    """A reader of records made in memory: the store layer only sees records."""

    name, version, split = "nuscenes", "v1.0-mini", "all"

    def __init__(self, root: Path, n_scans=3, cams=("CAM_FRONT", "CAM_BACK"), focal=1266.4):
        self.root = root
        K = np.array([[focal, 0, 816.3], [0, focal, 491.5], [0, 0, 1.0]])
        self.scans = [
            ScanInfo(
                id=f"lidar{i}", token=f"sample{i}", lidar=f"samples/LIDAR_TOP/{i}.pcd.bin",
                label=f"lidarseg/{i}.bin" if i else None, split="train" if i < 2 else "val",
                timestamp_us=1_000_000 + 500_000 * i,
                views=tuple(
                    View(camera=c, image=f"samples/{c}/{i}.jpg", hw=(900, 1600), K=K,
                         T_lidar_cam=make_T(rot_z(0.1 * j), [0.7, 0.1 * i, -0.3]),
                         T_lidar_cam_lidar_time=make_T(rot_z(0.1 * j), [0.7, 0.0, -0.3]),
                         t_cam_us=1_000_000 + 500_000 * i - 10_000 * (j + 1), t_lidar_us=1_000_000 + 500_000 * i)
                    for j, c in enumerate(cams)),
            )
            for i in range(n_scans)
        ]

    def verify(self, info):
        return 100 + int(info.id[-1])

    def load(self, info):
        n = self.verify(info)
        return Scan(info=info, points=np.zeros((n, 4), np.float32), raw_labels=None, labels=None)


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(path)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def test_calib_tables_roundtrip(tmp_path):
    reader = FakeReader(tmp_path)
    with pytest.warns(SegprepWarning, match=rf"^{tmp_path}: 1 of 2 train scans have no label file \(first: scan lidar0, "
                      r"samples/LIDAR_TOP/0.pcd.bin\); they can only be unlabeled$"):
        summary = write_calibration(reader, tmp_path / "s.zarr", {"lidar1"}, PARAMS)
    assert summary == {"scans": 3, "views": 6, "labeled": 1, "unchanged": False}
    g = open_store(tmp_path / "s.zarr", dataset="nuscenes")
    v, s = g["views"], g["scans"]
    assert v.attrs["count"] == 6 and s.attrs["count"] == 3
    assert list(v["camera"][...]) == ["CAM_FRONT", "CAM_BACK"] * 3
    assert list(v["scan_index"][...]) == [0, 0, 1, 1, 2, 2]
    view = reader.scans[2].views[1]
    np.testing.assert_array_equal(v["T_lidar_cam"][5], view.T_lidar_cam)
    np.testing.assert_array_equal(v["K"][5], view.K)
    assert v["hw"][5].tolist() == [900, 1600] and v["t_cam_us"][5] == view.t_cam_us
    assert list(s["label"][...]) == ["", "lidarseg/1.bin", "lidarseg/2.bin"]
    assert s["has_labels"][...].tolist() == [False, True, True]
    assert s["labeled"][...].tolist() == [False, True, False]
    assert s["num_points"][...].tolist() == [100, 101, 102]


def test_calib_is_deterministic(tmp_path):
    for name in ("a.zarr", "b.zarr"):
        write_calibration(FakeReader(tmp_path), tmp_path / name, set(), PARAMS)
    assert _digest(tmp_path / "a.zarr") == _digest(tmp_path / "b.zarr")


def test_rerun_is_a_no_op_and_a_different_calibration_is_refused(tmp_path):
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    before = _digest(store)
    assert write_calibration(FakeReader(tmp_path), store, set(), PARAMS)["unchanged"]
    # refused, saying what differs
    with pytest.raises(InputError, match=r"different calibration \(its scans table has 3 rows, this run's 2;"):
        write_calibration(FakeReader(tmp_path, n_scans=2), store, set(), PARAMS)
    with pytest.raises(InputError, match=r"\(1 of its 3 scans rows differ in scans/labeled;"):
        write_calibration(FakeReader(tmp_path), store, {"lidar1"}, PARAMS)
    with pytest.raises(InputError, match=r"\(6 of its 6 views rows differ in views/K;"):
        write_calibration(FakeReader(tmp_path, focal=1000.0), store, set(), PARAMS)
    other = FakeReader(tmp_path)
    other.split = "train"
    with pytest.raises(InputError, match=r"\(its split is 'all', this run's 'train';"):
        write_calibration(other, store, set(), PARAMS)
    with pytest.raises(InputError, match=r"\(its calib options are \{.*'split_seed': 0.*\}, this run's \{.*'split_seed': 1"):
        write_calibration(FakeReader(tmp_path), store, set(), {**PARAMS, "split_seed": 1})
    assert _digest(store) == before
    write_calibration(FakeReader(tmp_path, n_scans=2), store, set(), PARAMS, overwrite=True)
    assert open_store(store)["scans"].attrs["count"] == 2


@pytest.mark.parametrize("lock", ["masks.use.lock", "rays.create.lock"])
def test_overwrite_is_refused_while_a_job_uses_a_group_or_opens_it(tmp_path, lock):
    """A job holds its group's use lock while it runs, and its create lock while it opens the group (where it
    checks that the store is still the one it read): calib --overwrite is refused under either."""
    from segprep.file_lock import FileLock

    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    (store / ".segprep" / "locks").mkdir(parents=True)
    held = FileLock(store / ".segprep" / "locks" / lock)
    held.acquire(exclusive=lock.endswith("create.lock"), blocking=True)
    try:
        with pytest.raises(InputError, match=rf"s.zarr/{lock.split('.')[0]}: is in use by another segprep process"):
            write_calibration(FakeReader(tmp_path, n_scans=2), store, set(), PARAMS, overwrite=True)
    finally:
        held.release()
    assert open_store(store)["scans"].attrs["count"] == 3  # the old store
    write_calibration(FakeReader(tmp_path, n_scans=2), store, set(), PARAMS, overwrite=True)
    assert open_store(store)["scans"].attrs["count"] == 2


def test_a_lock_file_names_its_holder_only_while_held_exclusively(tmp_path):
    """What `holder()` tells another process; a released lock (or one made shared, as a group's use lock after an
    --overwrite swapped it in) is empty, so no stale pid is named and stores compare file for file."""
    import socket

    from segprep.file_lock import FileLock

    path = tmp_path / "x.lock"
    lock = FileLock(path)
    assert lock.acquire(exclusive=True, blocking=False)
    assert FileLock(path).holder() == f"pid {os.getpid()} on {socket.gethostname()}"
    assert lock.acquire(exclusive=False, blocking=False) and path.read_bytes() == b""
    lock.release()
    assert lock.acquire(exclusive=True, blocking=False) and path.stat().st_size > 0
    lock.release()
    assert path.read_bytes() == b"" and FileLock(path).holder() == "another process"


def test_a_store_path_that_is_a_link_to_nothing_is_refused_before_the_scans_are_read(tmp_path):
    store = tmp_path / "s.zarr"
    store.symlink_to(tmp_path / "gone.zarr")
    reader = FakeReader(tmp_path)
    reader.verify = None  # reading a scan would fail: the refusal comes first
    for overwrite in (False, True):
        with pytest.raises(InputError, match=r"s.zarr: is a symbolic link to nothing \(.*gone.zarr\); remove it"):
            write_calibration(reader, store, set(), PARAMS, overwrite=overwrite)
    assert store.is_symlink() and sorted(p.name for p in tmp_path.iterdir()) == ["s.zarr"]


def test_a_store_another_calib_made_meanwhile_is_kept(tmp_path, monkeypatch):
    """Two calibs of one new path at once: the one that finishes second is refused, naming the path, and the
    first one's store is kept as it was (before, the second replaced it, whatever its calibration)."""
    from segprep.store import calib

    first = tmp_path / "first.zarr"
    write_calibration(FakeReader(tmp_path, n_scans=2), first, set(), PARAMS)
    store = tmp_path / "s.zarr"
    real = calib.write_table

    def beside(group, name, columns):  # while this calib builds its store, the other one's lands at the path
        if not store.exists():
            shutil.copytree(first, store)
        return real(group, name, columns)

    monkeypatch.setattr(calib, "write_table", beside)
    with pytest.raises(InputError, match=r"s.zarr: was created by another process while this one wrote the store, "
                                         r"and is kept \(rerun to compare the calibrations\)"):
        write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    monkeypatch.undo()
    assert _digest(store) == _digest(first)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "samples") == ["first.zarr", "s.zarr"]
    with pytest.raises(InputError, match="different calibration"):  # the rerun compares
        write_calibration(FakeReader(tmp_path), store, set(), PARAMS)


@pytest.mark.parametrize("fail", ["ctrl-c", "sigterm", "rename"])
def test_overwrite_swaps_the_store_whole_or_keeps_the_old_one(tmp_path, monkeypatch, fail):
    """A Ctrl-C, or a scheduler's SIGTERM as `segprep calib` takes it, at the first rename of the swap is held
    until both are done (the new store, nothing left beside it); a failed second rename puts the old store back.
    Never no store at the path."""
    import os
    import signal

    from segprep.interrupts import Stopped, stops_raise
    from segprep.store import store as store_module

    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    old = _digest(store)
    real = os.replace
    calls = []

    def replace(src, dst):  # os.replace is every module's: the swap's two renames are those of whole stores
        if Path(src) == store or Path(dst) == store:
            calls.append((Path(src).name, Path(dst).name))
            if fail != "rename" and len(calls) == 1:  # arrives between the two renames
                os.kill(os.getpid(), signal.SIGINT if fail == "ctrl-c" else signal.SIGTERM)
            if fail == "rename" and len(calls) == 2:
                raise OSError(28, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(store_module.os, "replace", replace)
    with pytest.raises({"ctrl-c": KeyboardInterrupt, "sigterm": Stopped, "rename": OSError}[fail]), stops_raise():
        write_calibration(FakeReader(tmp_path, n_scans=2), store, set(), PARAMS, overwrite=True)
    monkeypatch.undo()
    new = _digest(store)
    assert calls[0][0] == "s.zarr" and calls[1][1] == "s.zarr"
    assert (new != old) if fail != "rename" else (new == old)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "samples") == ["s.zarr"]


def test_a_store_a_killed_swap_moved_aside_is_named_then_deleted_by_the_next_calib(tmp_path):
    """SIGKILL between the swap's two renames leaves no store at the path and the old one moved aside: opening the
    path names it (not one whose delete was cut short); the next calib writes the store and deletes both, and not
    what another store's swap left (a name with glob characters matches only itself)."""
    import os

    store = tmp_path / "s[1].zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    aside = tmp_path / ".s[1].zarr.old-4242-0a1b2c3d"
    os.replace(store, aside)
    (tmp_path / ".s[1].zarr.old-77-ffffffff" / "masks").mkdir(parents=True)  # a delete cut short
    others = [tmp_path / ".s1.zarr.old-4242-0a1b2c3d", tmp_path / ".s[1].zarr.old-4242"]  # not this swap's names
    for other in others:
        shutil.copytree(aside, other)
    with pytest.raises(InputError, match=r"s\[1\].zarr: no segprep store here, but .s\[1\].zarr.old-4242-0a1b2c3d "
                                         r"beside it is the store here before a `segprep calib --overwrite` that was "
                                         r"killed while replacing it: rerun that calib to finish, or rename "
                                         r".s\[1\].zarr.old-4242-0a1b2c3d back to s\[1\].zarr"):
        open_store(store)
    write_calibration(FakeReader(tmp_path, n_scans=2), store, set(), PARAMS)
    assert open_store(store)["scans"].attrs["count"] == 2
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "samples") == sorted(
        [store.name] + [p.name for p in others])
    with pytest.raises(InputError, match=r"t.zarr: no segprep store here \(run `segprep calib` first\)"):
        open_store(tmp_path / "t.zarr")


def test_the_build_a_killed_calib_left_is_deleted_by_the_next_one_and_only_that(tmp_path):
    """A calib (synth, export-sam) SIGKILLed while it built the new store left `.NAME.build-HOST-PIDNS-PID-...` for
    good (a hidden copy of a store, or of a whole dataset for synth). The next build at that path deletes it when
    its process is gone: made on this host in this PID namespace by a PID that runs nothing now, or by this PID
    in a former process. A running process's, another host's or namespace's, or another path's are kept."""
    import os
    import socket
    import subprocess

    from segprep.atomic_file import _pid_namespace, build_directory, dead_builds

    store = tmp_path / "s.zarr"
    gone = subprocess.Popen(["true"])
    gone.wait()  # its PID runs nothing now
    here = f"{socket.gethostname()}-{_pid_namespace()}"
    dead = [tmp_path / f".s.zarr.build-{here}-{gone.pid}-0a1b2c3d",
            tmp_path / f".s.zarr.build-{here}-{os.getpid()}-0a1b2c3d"]  # this PID's, made by no build of this process
    kept = [tmp_path / f".s.zarr.build-{here}-1-0a1b2c3d",  # PID 1 runs
            tmp_path / f".s.zarr.build-{socket.gethostname()}x-{_pid_namespace()}-{gone.pid}-0a1b2c3d",  # other host
            tmp_path / f".s.zarr.build-{socket.gethostname()}-{_pid_namespace() + 1}-{gone.pid}-0a1b2c3d",  # container
            tmp_path / f".s.zarr.build-{here}-{2**70}-0a1b2c3d",  # no PID is that large: not a name segprep gave
            tmp_path / f".t.zarr.build-{here}-{gone.pid}-0a1b2c3d"]  # another store's
    for d in [*dead, *kept]:
        (d / "scans").mkdir(parents=True)
    assert dead_builds(store) == sorted(dead)
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "samples") == sorted(
        [store.name] + [p.name for p in kept])
    built = build_directory(tmp_path / ("n" * 255))  # any name that fits gets a build directory
    assert built.is_dir() and len(os.fsencode(built.name)) <= 255
    assert dead_builds(tmp_path / ("n" * 255)) == []  # this process's own is not taken for a former one's


def test_swap_directory_replaces_whole_and_a_second_rename_that_fails_puts_the_old_back(tmp_path, monkeypatch):
    import os

    from segprep import atomic_file as af

    target, built = tmp_path / "out", tmp_path / ".out.new"
    target.mkdir()
    (target / "old").write_text("old")
    built.mkdir()
    (built / "new").write_text("new")
    real = os.replace

    def second_fails(src, dst):
        if Path(src) == built:
            raise OSError(28, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(af.os, "replace", second_fails)
    with pytest.raises(OSError):
        af.swap_directory(built, target)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.new", "out"] and (target / "old").is_file()
    af.swap_directory(built, target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"] and [p.name for p in target.iterdir()] == ["new"]


def test_bad_calibration_writes_nothing(tmp_path):
    with pytest.raises(InputError, match=r"CAM_FRONT/0.jpg: invalid intrinsics"):
        write_calibration(FakeReader(tmp_path, focal=0.0), tmp_path / "s.zarr", set(), PARAMS)
    assert list(tmp_path.iterdir()) == []


def test_a_store_build_that_fails_on_a_full_disk_leaves_nothing_though_other_writes_were_in_flight(tmp_path):
    """A failed zarr write leaves its sibling chunk writes running on zarr's I/O thread; removing the build
    directory at once let them create it again (seen once in CI's full-disk calib case). 20 tries of a
    64-chunk array written under a 600-byte file size limit, in a process of its own: no build is left, and
    nothing is said about tasks destroyed pending."""
    import subprocess
    import sys

    script = f"""
import os, resource, signal
import numpy as np
from pathlib import Path
from segprep.store.store import atomic_store
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (600, 600))
for k in range(20):
    try:
        with atomic_store(Path({str(tmp_path)!r}) / f"s{{k}}.zarr", overwrite=False) as g:
            a = g.create_array("x", shape=(64, 100), chunks=(1, 100), dtype="float64", compressors=None)
            a[:] = np.random.default_rng(k).random((64, 100))
    except OSError as e:  # segprep.errors.write_error: an environment failure
        assert "cannot write the store (File too large)" in str(e), e
    else:
        raise AssertionError("the write did not fail")
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    assert r.stderr == ""


@pytest.mark.parametrize("error", [0.8e-5, 1.5e-5])
def test_calib_and_later_reads_agree_on_a_rigid_transform(tmp_path, error):
    """|R R^T - I| = error on the diagonal: calib and read_view_calibration (rays, train, viz) use one
    tolerance (geometry.RIGID_TOL), so a store calib wrote is never refused later as "edited"."""
    import dataclasses

    from segprep.geometry import RIGID_TOL
    from segprep.store.tables import read_view_calibration

    reader = FakeReader(tmp_path)
    v = reader.scans[1].views[0]
    T = v.T_lidar_cam.copy()
    T[:3, :3] *= np.sqrt(1 + error)
    reader.scans[1] = dataclasses.replace(reader.scans[1], views=(dataclasses.replace(v, T_lidar_cam=T),
                                                                  *reader.scans[1].views[1:]))
    store = tmp_path / "s.zarr"
    if error > RIGID_TOL:
        with pytest.raises(InputError, match="CAM_FRONT/1.jpg: camera-to-LiDAR transform of CAM_FRONT is not a rigid"):
            write_calibration(reader, store, set(), PARAMS)
        assert not store.exists()
    else:
        write_calibration(reader, store, set(), PARAMS)
        out = read_view_calibration(open_store(store), store)
        np.testing.assert_array_equal(out["T_lidar_cam"][2], T)


def test_other_dataset_and_schema_version_are_refused(tmp_path):
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    with pytest.raises(InputError, match="holds dataset 'nuscenes', not 'semantickitti'"):
        open_store(store, dataset="semantickitti")
    g = zarr.open_group(str(store), mode="r+")
    meta = dict(g.attrs)["segprep"]
    g.attrs["segprep"] = {**meta, "schema_version": 0}
    with pytest.raises(InputError, match="schema version 0 is not supported"):
        open_store(store)


def test_layout_violations_are_refused(tmp_path):
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    g = zarr.open_group(str(store), mode="r+")
    del g["views"]["K"]
    with pytest.raises(InputError, match="does not match its schema: views.*'K' is a required property"):
        open_store(store)


@pytest.mark.parametrize("bad, held", [(-1, "-1..2"), (3, "0..3")])
def test_a_view_of_no_scan_is_refused(tmp_path, bad, held):
    """views/scan_index outside the scans table (an edited store) would read another scan's points."""
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    views = zarr.open_group(str(store / "views"), mode="r+")
    index = views["scan_index"][...]
    index[-1] = bad
    views["scan_index"][...] = index
    with pytest.raises(InputError, match=rf"views/scan_index holds {held}, outside the 3 rows of scans"):
        open_store(store, reads=())


def _edit_views(array: str, row: int, value):
    def edit(store: Path):
        a = zarr.open_group(str(store / "views"), mode="r+")[array]
        rows = a[...]
        rows[row] = value(rows[row])
        a[...] = rows
    return edit


def _views_hw_metadata(store: Path):
    import json

    meta = store / "views" / "hw" / "zarr.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "data_type": "nope"}))


@pytest.mark.parametrize("edit, file, problem", [
    (_edit_views("scan_index", 0, lambda i: 1), "views",
     r"view 0: views/scan does not match scans row 1 \(lidar1\), the row views/scan_index gives it"),
    (_edit_views("t_lidar_us", 2, lambda t: t + 1), "views", r"view 2: views/t_lidar_us does not match scans row 1"),
    (_edit_views("t_cam_us", 1, lambda t: 2**62), "views", r"views/t_cam_us holds 4611686018427387904, beyond"),
    (_edit_views("hw", 4, lambda hw: [0, 0]), "views", r"view 4: views/hw is \[0, 0\], not an image size"),
    (_views_hw_metadata, "views/hw/zarr.json", r"cannot be read \(.*nope"),
], ids=["scan_index of another scan", "t_lidar_us of another time", "t_cam_us out of range", "hw zero",
        "metadata zarr refuses"])
def test_calib_tables_that_disagree_are_refused_naming_the_table(tmp_path, edit, file, problem):
    """An edited store whose views would read another scan's points or times, or hold no image, is refused
    when it is opened, with the table (or the file) named."""
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    open_store(store)
    edit(store)
    with pytest.raises(InputError, match=problem) as e:
        open_store(store, reads=())
    assert e.value.path == str(store / file)


@pytest.mark.parametrize("column, value, problem", [
    ("K", lambda K: K * [[1, 1, 1], [1, 1, 1], [0, 0, 5]], "K is not a pinhole camera's"),
    ("K", lambda K: K + [[0, 0, 0], [1, 0, 0], [0, 0, 0]], "K is not a pinhole camera's"),
    ("T_lidar_cam", lambda T: T + np.pad([[1e300]], ((0, 3), (3, 0))),
     "T_lidar_cam is not a rigid transform within 10000 m of the LiDAR"),
])
def test_a_view_that_is_no_pinhole_camera_on_a_rig_is_refused(tmp_path, column, value, problem):
    from segprep.store.tables import read_view_calibration

    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    _edit_views(column, 3, lambda a: value(np.asarray(a)))(store)
    with pytest.raises(InputError, match=rf"view 3 \(CAM_BACK of scan lidar1\): {problem}"):
        read_view_calibration(open_store(store), store)


@pytest.mark.parametrize("doc", ['"nuscenes"', "[1, 2]"])
def test_a_store_whose_metadata_is_no_json_object_says_so(tmp_path, doc):
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    (store / "zarr.json").write_text(doc)
    with pytest.raises(InputError, match=r"s.zarr: cannot open the store \(zarr.json is not a JSON object\)$"):
        open_store(store)


def test_metadata_this_user_may_not_read_is_told_so_not_to_be_replaced(tmp_path, monkeypatch):
    """Permission denied on a zarr.json: the advice is the permissions, not copying or recomputing (the data may
    be intact). Root ignores permission bits, so the read is made to fail."""
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    locked, read_bytes = store / "views" / "hw" / "zarr.json", Path.read_bytes

    def read(self):
        if self == locked:
            raise PermissionError(13, "Permission denied", str(self))
        return read_bytes(self)

    monkeypatch.setattr(Path, "read_bytes", read)
    with pytest.raises(InputError, match=r"cannot be read \(permission denied: this user may not read it\); fix its "
                                         r"permissions \(its data may be intact\)$") as e:
        open_store(store)
    assert e.value.path == str(locked)


def test_wrong_dtype_is_refused(tmp_path):
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    g = zarr.open_group(str(store), mode="r+")
    del g["views"]["hw"]
    g["views"].create_array("hw", shape=(6, 2), dtype="float32")
    with pytest.raises(InputError, match="views/arrays/hw/dtype"):
        open_store(store)


def test_not_a_store(tmp_path):
    with pytest.raises(InputError, match="no segprep store here"):
        open_store(tmp_path / "missing.zarr")
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w", zarr_format=3)
    with pytest.raises(InputError, match="not a segprep store"):
        open_store(tmp_path / "plain.zarr")


def test_summary_reports_groups_and_completeness(tmp_path):
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, {"lidar1"}, PARAMS)
    text = format_summary(str(store), store_summary(open_store(store)))
    assert "dataset   nuscenes  version v1.0-mini  split all" in text
    assert "views           6 rows  complete 6/6 (100.0 %)" in text
    assert "scans     train 2, val 1; with labels 2; labeled subset 1" in text


@pytest.mark.parametrize("table", ["scans", "views"])
def test_a_store_without_a_calib_table_is_refused_naming_it(tmp_path, table):
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    shutil.rmtree(store / table)
    with pytest.raises(InputError) as e:
        open_store(store)
    assert e.value.message == (f"{store}: the store has no {table!r} group (was it created by segprep calib? rerun "
                               "calib with --overwrite)")


def test_table_chunks_of_fill_values_are_stored_and_a_lost_one_is_refused(tmp_path):
    """No scan in the labeled subset: scans/labeled is all False, its fill value, and still has its chunk file,
    so an absent chunk file is lost data, refused on open (zarr alone would read it as False)."""
    store = tmp_path / "s.zarr"
    write_calibration(FakeReader(tmp_path), store, set(), PARAMS)
    lost = store / "scans" / "labeled" / "c" / "0"
    assert lost.is_file()
    lost.unlink()
    with pytest.raises(InputError) as e:
        open_store(store)
    assert e.value.message == (f"{lost}: missing (1 data file of group scans is absent: copied incompletely? copy the "
                               "store again, or rerun `segprep calib` with --overwrite, which also deletes the masks "
                               "and rays)")


def test_atomic_path_renames_whole_files_durably_and_leaves_nothing_on_failure(tmp_path, monkeypatch):
    import os

    import segprep.atomic_file as af

    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(af.os, "fsync", lambda fd: (synced.append(os.readlink(f"/proc/self/fd/{fd}")),
                                                    real_fsync(fd)))
    path = tmp_path / "a.bin"
    with af.atomic_path(path, suffix=".png") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".png") and af.TMP_MARK in tmp.name
        tmp.write_bytes(b"new")
    assert path.read_bytes() == b"new" and synced == [str(tmp), str(tmp_path)]  # the file, then its directory
    with pytest.raises(KeyError):
        with af.atomic_path(path) as tmp:
            tmp.write_bytes(b"half")
            raise KeyError("interrupted")
    with pytest.raises(FileExistsError):
        af.atomic_write(path, b"other", exclusive=True)
    assert path.read_bytes() == b"new" and sorted(tmp_path.iterdir()) == [path]
    synced.clear()
    af.atomic_write(tmp_path / "b.bin", b"fast", durable=False)
    assert (tmp_path / "b.bin").read_bytes() == b"fast" and synced == []


def test_atomic_write_takes_any_file_name_that_fits(tmp_path):
    import os

    import segprep.atomic_file as af

    # the longest names, a multi-byte character cut at either byte (whatever the PID's digits), a name that is
    # not UTF-8 (a Latin-1 path from argv)
    names = ["a" * 255, "é" * 125 + "a.png", "b" + "é" * 125 + ".png", os.fsdecode(b"caf\xe9.bin")]
    for name in names:
        path = tmp_path / name
        af.atomic_write(path, b"x")
        assert path.read_bytes() == b"x"
        with af.atomic_path(path, suffix=".png") as tmp:
            assert len(os.fsencode(tmp.name)) <= af.NAME_MAX and tmp.name.endswith(".png")
            tmp.write_bytes(b"y")
        assert path.read_bytes() == b"y"
    assert sorted(os.listdir(tmp_path)) == sorted(names)
