"""The open check against incomplete stores: a missing calib table, a group directory without its zarr.json, and
data files lost on the way (zarr would read them as fill values). Every command that opens the store refuses one
in one line (exit 2); `--overwrite` replaces a broken masks / rays group, `--resume` recomputes the shards that lost
files; writers at work are never refused.

A synthetic nuScenes dataset (2 scans x 6 cameras = 12 views) is calibrated, masked (SLIC) and rayed once, with
4 views per Zarr shard (3 shards); each test damages a copy of that store.
"""

import json
import os
import shutil
import time
from pathlib import Path

import cli_process
import numpy as np
import pytest
from shared import tree_digest
import zarr

from segprep.errors import InputError
from segprep.store import open_store
from segprep.store.integrity import EVERY_CHUNK_STORED
from segprep.store.sharded import Column, ShardedGroup
from segprep.store.summary import store_summary

PER_SHARD = 4
TRAIN = ("--mode", "no-sam", "--max-steps", 1, "--epochs", 1, "--width", 4, "--max-points", 1500, "--threads", 1)


def segprep(*args, **kw):
    return cli_process.run([str(a) for a in args], **kw)


def ok(r):
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def one_line(r, code: int = 2) -> str:
    """The single stderr line of a refused command, checked: exit code, `error: `, no traceback, no warning."""
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    assert r.returncode == code, f"exit {r.returncode}, expected {code}: {r.stderr}"
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


def masks(store, root, *extra, **kw):
    return segprep("masks", "--dataset", "nuscenes", "--root", root, "--store", store, "--generator", "slic",
                   "--views-per-shard", PER_SHARD, *extra, **kw)


def rays(store, root, *extra):
    return segprep("rays", "--dataset", "nuscenes", "--root", root, "--store", store, "--views-per-shard", PER_SHARD,
                   *extra)


def readers(store, root, out):
    """Every command that reads the store (train: a mode that uses only rays)."""
    return {
        "inspect": ("inspect", store),
        "parallax": ("parallax", "--dataset", "nuscenes", "--root", root, "--store", store, "--summary-only"),
        "train": ("train", "--dataset", "nuscenes", "--root", root, "--store", store, "--out", out, *TRAIN),
    }


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    base = tmp_path_factory.mktemp("integrity")
    root, store = base / "ds", base / "s.zarr"
    ok(segprep("synth", "--format", "nuscenes", "--out", root, "--scans", 2, "--image-scale", 0.25))
    ok(segprep("calib", "--dataset", "nuscenes", "--root", root, "--store", store, "--labeled-fraction", 0.5))
    ok(masks(store, root))
    ok(rays(store, root))
    return {"root": root, "store": store, "masks": tree_digest(store / "masks"), "rays": tree_digest(store / "rays")}


@pytest.fixture
def store(data, tmp_path):
    shutil.copytree(data["store"], tmp_path / "e.zarr")
    return tmp_path / "e.zarr"


# ---- 7: a store without a calib table ------------------------------------------------------

@pytest.mark.parametrize("table", ["scans", "views"])
def test_a_store_without_a_calib_table_is_refused_by_every_command(data, store, tmp_path, table):
    shutil.rmtree(store / table)
    line = (f"error: {store}: the store has no {table!r} group (was it created by segprep calib? rerun calib "
            "with --overwrite)")
    with pytest.raises(InputError) as e:
        open_store(store)
    assert f"error: {e.value.message}" == line
    runs = [segprep(*args) for args in readers(store, data["root"], tmp_path / "run").values()]
    runs += [masks(store, data["root"], "--resume"), rays(store, data["root"], "--resume")]
    for r in runs:  # before: rays, parallax, train crashed (KeyError: 'scans', exit 1)
        assert one_line(r) == line, r.args
    ok(segprep("calib", "--dataset", "nuscenes", "--root", data["root"], "--store", store, "--overwrite"))
    assert table in open_store(store)


def test_a_calib_table_without_its_zarr_json_is_refused(data, store):
    (store / "scans" / "zarr.json").unlink()
    assert one_line(segprep("inspect", store)) == (
        f"error: {store}/scans: is incomplete (its zarr.json is missing); rerun `segprep calib` with --overwrite, "
        "which also deletes the masks and rays")


# ---- 8: a per-view group directory without its zarr.json -----------------------------------

@pytest.mark.parametrize("group", ["masks", "rays"])
@pytest.mark.parametrize("folder", ["", "/done", "/count"])  # the group's, or one of its arrays'
def test_a_group_without_its_zarr_json_is_refused_by_its_readers_and_continuers(data, store, tmp_path, group,
                                                                                folder):
    if folder == "/count" and group == "masks":
        folder = "/iou"
    (store / f"{group}{folder}" / "zarr.json").unlink()
    line = (f"error: {store}/{group}{folder}: is incomplete (its zarr.json is missing); recompute it with "
            f"`segprep {group} --overwrite`")
    before = tree_digest(store)
    for name, args in readers(store, data["root"], tmp_path / "run").items():
        if name == "inspect" or group == "rays" and name == "train":  # parallax reads neither group, train rays only
            assert one_line(segprep(*args)) == line, name
        else:  # goes on beside a group it does not read
            ok(segprep(*args))
    write = masks if group == "masks" else rays
    for extra in ((), ("--resume",), ("--shard", "1/2")):
        assert one_line(write(store, data["root"], *extra)) == line, extra
    if group == "masks":  # the rays job reads the masks
        assert one_line(rays(store, data["root"], "--overwrite")) == line
    assert tree_digest(store) == before


@pytest.mark.parametrize("group", ["masks", "rays"])
def test_inspect_shows_the_store_beside_a_group_it_cannot_use(data, store, group):
    """inspect is what one runs to see what is wrong: the other groups are summarised (text and JSON), the unusable
    one says why, and the exit code and stderr line are those of every command reading it (before: that line only)."""
    zarr.open_group(str(store), mode="r+").create_array("extra", shape=(2,), dtype="int8")  # not a group: left out
    assert json.loads(ok(segprep("inspect", "--json", store)).stdout)["groups"].keys() == {"masks", "rays", "scans",
                                                                                         "views"}
    (store / group / "done" / "zarr.json").unlink()
    line = (f"{store}/{group}/done: is incomplete (its zarr.json is missing); recompute it with "
            f"`segprep {group} --overwrite`")
    other = "rays" if group == "masks" else "masks"
    r = segprep("inspect", store)
    assert one_line(r) == f"error: {line}"
    assert f"  {group:<8} unusable: {line}" in r.stdout.splitlines(), r.stdout
    assert f"  {other:<8}       12 rows  complete 12/12 (100.0 %)" in r.stdout, r.stdout
    r = segprep("inspect", "--json", store)
    assert one_line(r) == f"error: {line}"
    groups = json.loads(r.stdout)["groups"]
    assert groups[group] == {"problem": line} and groups[other]["done"] == 12 and set(groups) >= {"scans", "views"}


@pytest.mark.parametrize("group", ["masks", "rays"])
@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("folder", ["", "/done"])
def test_overwrite_recomputes_a_group_without_its_zarr_json(data, store, group, n, folder):
    (store / f"{group}{folder}" / "zarr.json").unlink()
    write = masks if group == "masks" else rays
    for k in range(n):
        ok(write(store, data["root"], "--overwrite", *(("--shard", f"{k}/{n}") if n > 1 else ())))
    assert tree_digest(store / group) == data[group]  # as the uninterrupted run wrote it
    assert not list((store / ".segprep" / "tmp").iterdir())  # the broken group is gone, not kept aside
    ok(segprep("inspect", store))


COLUMNS = [Column("value", "float32", (3,), float("nan"))]


def demo_group(store: Path) -> None:
    """A generic view-sharded group (not masks or rays), 3 shards of 5, 5 and 2 views, all written."""
    with ShardedGroup.open(store, "demo", COLUMNS, {}, views_per_shard=5) as g:
        for j in g.owned_shards():
            with g.claim(j):
                g.write(j, {"value": np.ones((len(g.shard_rows(j)), 3))})


def test_sharded_group_open_replaces_a_broken_group_only_on_overwrite(store):
    """The writer itself: a group without its zarr.json is never continued or joined, and replaced whatever N."""
    cols = COLUMNS
    demo_group(store)
    (store / "demo" / "zarr.json").unlink()
    for mode, shard in (("create", (0, 1)), ("resume", (0, 1)), ("create", (1, 2))):
        with pytest.raises(InputError, match=r"demo: is incomplete \(its zarr.json is missing\); recompute it with "
                                             r"--overwrite$"):
            ShardedGroup.open(store, "demo", cols, {}, mode=mode, shard=shard)
    with pytest.raises(InputError, match="demo: is incomplete"):
        open_store(store)["demo"]
    with ShardedGroup.open(store, "demo", cols, {}, mode="overwrite", shard=(1, 2), views_per_shard=5) as g:
        assert not g.done().any() and not g.recompute
    assert "demo" in open_store(store)


def test_a_new_group_of_many_views_gets_96_views_per_shard_and_a_group_keeps_its_own(store, monkeypatch):
    """Above 65,536 views (nuScenes trainval: 204k) a new group gets 96 views per shard, not 16: every per-view
    column is a file per shard, which each job start and `inspect` reads. An existing group keeps its own."""
    from segprep.store import sharded
    from segprep.store.sharded import rows_to_compute

    assert sharded.default_views_per_shard(65_536) == 16 and sharded.default_views_per_shard(65_537) == 96
    demo_group(store)  # 5 views per shard
    monkeypatch.setattr(sharded, "LARGE_GROUP_VIEWS", 10)  # the store's 12 views count as many
    with ShardedGroup.open(store, "demo", COLUMNS, {}, mode="resume") as g:
        assert g.views_per_shard == 5 and g.pending() == ({}, 12)
    with ShardedGroup.open(store, "other", COLUMNS, {}) as g:
        assert g.views_per_shard == 96 and g.n_shards == 1
        assert g.group["value"].shards == (96, 3)
    # what a job plans before the group exists (its inputs are checked first) uses the same default
    monkeypatch.setattr(sharded, "LARGE_VIEWS_PER_SHARD", 8)  # 2 shards: views 0-7, 8-11
    todo = rows_to_compute(store, open_store(store), "third", 12, "create", (1, 2), None)
    assert todo.tolist() == [False] * 8 + [True] * 4
    with ShardedGroup.open(store, "third", COLUMNS, {}, shard=(1, 2)) as g:
        assert g.views_per_shard == 8 and g.owned_shards() == [1]


def test_a_process_reads_the_done_flags_of_its_own_shards_only(store):
    """`pending` (every job start) and the end-of-job check of shards left to others read only the shards
    concerned: a column is a file per shard, and 1/N of them is what each of N processes needs."""
    from segprep.store.sharded import warn_if_left_undone

    demo_group(store)  # 3 shards of 5, 5 and 2 views
    with ShardedGroup.open(store, "demo", COLUMNS, {}, mode="resume", shard=(1, 3)) as g:
        reads, get = [], g._get
        g._get = lambda name, rows=slice(None): reads.append((name, rows)) or get(name, rows)
        assert g.pending() == ({}, 5)
        warn_if_left_undone(g, [])
        warn_if_left_undone(g, [2])  # done: no warning
        assert reads == [("done", slice(5, 10)), ("done", slice(10, 12))]
    with ShardedGroup.open(store, "demo", COLUMNS, {}, mode="resume") as g:  # one process: the column in one read
        reads, get = [], g._get
        g._get = lambda name, rows=slice(None): reads.append((name, rows)) or get(name, rows)
        assert g.pending() == ({}, 12)
        assert reads == [("done", slice(None))]


def test_a_recompute_killed_mid_shard_leaves_that_shard_to_do(store):
    """--overwrite --shard K/N (N > 1, the group's parameters) rewrites finished shards in place. Its done flags
    are cleared before the first column is rewritten, so a process killed before the new flags leaves the shard
    to --resume, not marked done over old and new columns mixed."""
    demo_group(store)
    with ShardedGroup.open(store, "demo", COLUMNS, {}, mode="overwrite", shard=(0, 2)) as g:
        assert g.recompute
        done = g._arrays["done"]

        class KilledBeforeDone:  # the state a SIGKILL leaves: every file written so far is whole
            def __setitem__(self, rows, value):
                if np.asarray(value).any():
                    raise KeyboardInterrupt
                done[rows] = value

        g._arrays["done"] = KilledBeforeDone()
        with g.claim(0), pytest.raises(KeyboardInterrupt):
            g.write(0, {"value": np.full((5, 3), 2.0)})
    with ShardedGroup.open(store, "demo", COLUMNS, {}, mode="resume", shard=(0, 2)) as g:
        assert g.pending()[0] == {0: [0, 1, 2, 3, 4]}
        assert g.done().tolist() == [False] * 5 + [True] * 7


def test_a_shard_left_to_a_process_that_stopped_is_told(store):
    """At a job's end, a shard it left to another process and still not done is told only once no process holds
    it (while held, it is still being written)."""
    import warnings

    from segprep.errors import SegprepWarning
    from segprep.file_lock import FileLock
    from segprep.store.sharded import warn_if_left_undone

    with ShardedGroup.open(store, "demo", COLUMNS, {}, views_per_shard=5) as g:  # nothing done yet
        holder = FileLock(store / ".segprep" / "locks" / "demo.shard-000000.lock")
        assert holder.acquire(exclusive=True, blocking=False)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            warn_if_left_undone(g, [0])
        holder.release()  # the process writing it stopped
        with pytest.warns(SegprepWarning, match=r"demo: 1 of the shards left to another process \(first: 0\) are "
                                                r"still not done: if that process stopped, run this command again"):
            warn_if_left_undone(g, [0])


def test_a_shard_its_holder_finishes_during_the_end_check_is_not_told(store):
    """The holder writes the shard's done flags, then lets go of its lock: a job whose end check first read the
    flags while the shard was held, then found the lock free, reads them again before telling."""
    import warnings

    from segprep.store.sharded import warn_if_left_undone

    with ShardedGroup.open(store, "demo", COLUMNS, {}, views_per_shard=5) as g:  # nothing done yet
        def holder_finishes_now(j):
            g._arrays["done"][g.shard_rows(j).start:g.shard_rows(j).stop] = True
            return False

        g.shard_in_use = holder_finishes_now
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            warn_if_left_undone(g, [0])


# ---- 9: lost data files ---------------------------------------------------------------------

def test_sharded_group_open_resumes_a_group_with_lost_files_by_recomputing_those_shards(store):
    """--resume clears the done flags of its finished shards that lost a file (recomputed whole, as never
    written), leaves other processes' to their --resume and a shard being rewritten to its writer; readers and a
    joining "create" refuse the group until then."""
    from segprep.errors import SegprepWarning
    from segprep.file_lock import FileLock

    demo_group(store)
    (store / "demo" / "value" / "c" / "2" / "0").unlink()
    lost = f"{store}/demo/value/c/2/0: missing (1 data file of group demo is absent: copied incompletely? "
    with pytest.raises(InputError) as e:
        ShardedGroup.open(store, "demo", COLUMNS, {}, mode="create", shard=(1, 2))
    assert e.value.message == lost + "copy it again, or recompute the lost shards with --resume)"
    with pytest.raises(InputError) as e:  # a resume that computes nothing (rays --segments-only)
        ShardedGroup.open(store, "demo", COLUMNS, {}, mode="resume", recompute_lost=False)
    assert e.value.message == lost + "copy it again, or recompute the lost shards with --resume)"
    with pytest.raises(InputError) as e:
        open_store(store)  # reads every group
    assert e.value.message == lost + "copy it again, or recompute the lost shards with --resume)"
    open_store(store, reads=())  # a job that reads no per-view group goes on
    told = f"{store}/demo/value/c/2/0: missing (1 data file of 1 written shard of group demo absent: copied " \
           "incompletely?); "
    with pytest.warns(SegprepWarning) as w:
        with ShardedGroup.open(store, "demo", COLUMNS, {}, mode="resume", shard=(1, 2)) as g:  # owns shard 1 only
            assert g.done().all()
    assert [str(x.message) for x in w] == [told + "the --resume of --shard 0/2 recomputes them"]
    holder = FileLock(store / ".segprep" / "locks" / "demo.shard-000002.lock")
    assert holder.acquire(exclusive=True, blocking=False)  # a writer at work on it
    with pytest.warns(SegprepWarning) as w:
        with ShardedGroup.open(store, "demo", COLUMNS, {}, mode="resume", shard=(0, 2)) as g:
            assert g.done().all()  # left to that writer
    assert [str(x.message) for x in w] == [
        f"{store}/demo/value/c/2/0: missing, in shard 2, which another process holds: left to it (if the group is "
        "still refused once that process ends, run this --resume again)"]
    holder.release()
    with pytest.warns(SegprepWarning) as w:
        with ShardedGroup.open(store, "demo", COLUMNS, {}, mode="resume") as g:
            assert g.pending() == ({2: [10, 11]}, 10)
            with g.claim(2):
                assert not g.shard_done(2).any() and np.isnan(g.refill(2, g.shard_done(2))["value"]).all()
                g.write(2, {"value": np.ones((2, 3))})
    assert [str(x.message) for x in w] == [told + "this job recomputes them"]
    assert open_store(store)["demo"]["done"][...].all()
    (store / "demo" / "value" / "c" / "2" / "0").unlink()  # a recompute of this process's shards needs no files
    with pytest.warns(SegprepWarning, match=r"of group demo absent: copied incompletely\?\); this job recomputes"):
        g = ShardedGroup.open(store, "demo", COLUMNS, {}, mode="overwrite", shard=(0, 2))  # its shards: 0, 2
    with g:
        assert g.recompute and not g.done()[[0, 10]].any() and g.done()[5]
        for j in g.owned_shards():
            with g.claim(j):
                g.write(j, g.blank(j))
    assert "demo" in open_store(store)


def test_a_group_whose_files_are_not_its_shards_is_not_continued(store):
    """Shard j must be file j of every array: lost files are mapped to the shards to recompute that way."""
    demo_group(store)
    g = zarr.open_group(store / "demo", mode="r+")
    del g["value"]
    g.create_array("value", shape=(12, 3), dtype="float32", chunks=(1, 3), shards=(6, 3), fill_value=float("nan"))
    with pytest.raises(InputError, match=r"demo: array value holds 6 views per file, the group's shards 5; run with "):
        ShardedGroup.open(store, "demo", COLUMNS, {}, mode="resume")


def test_lost_rays_files_are_refused_until_resume_recomputes_their_shards(data, store, tmp_path):
    (store / "rays" / "direction" / "c" / "0" / "0" / "0").unlink()
    (store / "rays" / "count" / "c" / "1").unlink()
    line = (f"error: {store}/rays/direction/c/0/0/0: missing (2 data files of group rays are absent: copied "
            "incompletely? copy it again, or recompute the lost shards with `segprep rays --resume` (and the job's "
            "options))")
    for name, args in readers(store, data["root"], tmp_path / "run").items():
        if name != "parallax":
            assert one_line(segprep(*args)) == line, name
    assert one_line(segprep("rays", "--dataset", "nuscenes", "--store", store, "--segments-only")) == line
    ok(masks(store, data["root"], "--resume"))  # a job that does not read the rays goes on, as a figure of masks
    viz = ("--dataset", "nuscenes", "--root", data["root"], "--store", store, "--view", 0)
    ok(segprep("viz", "masks", *viz, "--out", tmp_path / "m.png"))
    assert one_line(segprep("viz", "rays", *viz, "--out", tmp_path / "r.png")) == line
    r = ok(rays(store, data["root"], "--resume"))
    assert r.stderr.strip().splitlines() == [
        f"warning: {store}/rays/direction/c/0/0/0: missing (2 data files of 2 written shards of group rays absent: "
        "copied incompletely?); this job recomputes them"], r.stderr
    assert "8 views processed, 4 skipped" in r.stdout, r.stdout
    assert tree_digest(store / "rays") == data["rays"]  # byte-identical to the uninterrupted job
    ok(segprep("inspect", store))


def test_a_lost_masks_file_is_refused_by_the_rays_job_too(data, store, tmp_path):
    (store / "masks" / "segments" / "c" / "2" / "0" / "0").unlink()
    line = (f"error: {store}/masks/segments/c/2/0/0: missing (1 data file of group masks is absent: copied "
            "incompletely? copy it again, or recompute the lost shards with `segprep masks --resume` (and the job's "
            "options))")
    assert one_line(segprep("inspect", store)) == line
    viz = ("--dataset", "nuscenes", "--root", data["root"], "--store", store)
    ok(segprep("viz", "bev", *viz, "--scan", 0, "--out", tmp_path / "b.png"))  # reads no masks
    assert one_line(segprep("viz", "masks", *viz, "--view", 0, "--out", tmp_path / "m.png")) == line
    before = tree_digest(store / "rays")
    assert one_line(rays(store, data["root"], "--overwrite")) == line
    assert tree_digest(store / "rays") == before
    assert one_line(masks(store, data["root"], "--shard", "0/2")) == line  # joining it: refused too
    image = data["root"] / str(open_store(store, reads=())["views"]["image"][9])  # view 9: in shard 2
    hidden = image.with_name(image.name + ".away")
    image.rename(hidden)
    try:  # the resume needs shard 2's images: refused before the group is changed
        assert one_line(masks(store, data["root"], "--resume")) == f"error: {image}: image not found"
    finally:
        hidden.rename(image)
    assert open_store(store, reads=())["masks"]["done"][...].all()
    r = ok(masks(store, data["root"], "--resume"))
    assert "1 written shard of group masks absent" in r.stderr, r.stderr
    assert "4 images processed, 8 skipped" in r.stdout, r.stdout
    assert tree_digest(store / "masks") == data["masks"]


def test_a_calib_array_without_its_zarr_json_is_refused(data, store):
    (store / "views" / "K" / "zarr.json").unlink()
    line = (f"error: {store}/views/K: is incomplete (its zarr.json is missing); copy the store again, or rerun "
            "`segprep calib` with --overwrite, which also deletes the masks and rays")
    assert one_line(segprep("inspect", store)) == line
    assert one_line(masks(store, data["root"], "--resume")) == line


def test_overwrite_of_our_shards_tells_of_the_others_lost_files(data, store):
    (store / "masks" / "segments" / "c" / "1" / "0" / "0").unlink()  # shard 1: --shard 1/2's
    r = ok(masks(store, data["root"], "--overwrite", "--shard", "0/2"))
    assert r.stderr.strip().splitlines() == [
        f"warning: {store}/masks/segments/c/1/0/0: missing (1 data file of 1 written shard of group masks absent: "
        "copied incompletely?); the --resume of --shard 1/2 recomputes them"], r.stderr
    assert "store 8/12 views done" in r.stdout, r.stdout  # shard 1 is not counted
    r = ok(masks(store, data["root"], "--resume", "--shard", "1/2"))
    assert "store 12/12 views done" in r.stdout, r.stdout
    assert tree_digest(store / "masks") == data["masks"]


@pytest.mark.parametrize("lost", ["scans/num_points/c/0", "views/K/c/0/0/0"])
def test_a_lost_table_chunk_is_refused(data, store, tmp_path, lost):
    (store / lost).unlink()
    table = lost.split("/")[0]
    line = (f"error: {store}/{lost}: missing (1 data file of group {table} is absent: copied incompletely? copy the "
            "store again, or rerun `segprep calib` with --overwrite, which also deletes the masks and rays)")
    for name, args in readers(store, data["root"], tmp_path / "run").items():
        assert one_line(segprep(*args)) == line, name
    assert one_line(masks(store, data["root"], "--resume")) == line
    assert one_line(segprep("calib", "--dataset", "nuscenes", "--root", data["root"], "--store", store)) == line
    ok(segprep("calib", "--dataset", "nuscenes", "--root", data["root"], "--store", store, "--overwrite"))
    ok(segprep("inspect", store))


def test_files_of_fill_values_only_are_stored(data, tmp_path):
    """What makes an absent file lost data: SLIC's iou / stability are NaN (their fill value) in every view,
    and with an empty labeled subset scans/labeled is all False, yet their files exist."""
    store = data["store"]
    for name in ("iou", "stability"):
        assert sorted(p.name for p in (store / "masks" / name / "c").iterdir()) == ["0", "1", "2"], name
        assert np.isnan(zarr.open_array(str(store / "masks" / name), mode="r")[...]).all()
    empty = tmp_path / "z.zarr"
    ok(segprep("calib", "--dataset", "nuscenes", "--root", data["root"], "--store", empty, "--labeled-fraction", 0.4))
    assert not zarr.open_array(str(empty / "scans" / "labeled"), mode="r")[...].any()
    assert (empty / "scans" / "labeled" / "c" / "0").is_file()
    for group in ("views", "scans", "masks", "rays"):
        assert zarr.open_group(str(store / group), mode="r").attrs[EVERY_CHUNK_STORED] is True


def test_shards_not_done_need_no_files(data, store):
    """A shard without its done file is one a writer has not finished: its other files may be absent, or some of
    them present (a writer between its data files and its done file)."""
    for key in ("done/c/1", "segments/c/1/0/0", "iou/c/1/0"):
        (store / "masks" / key).unlink()
    summary = store_summary(open_store(store))
    assert summary["groups"]["masks"]["done"] == 8


def test_a_writer_at_work_is_never_refused(data, tmp_path):
    """Readers opening the store again and again while a masks job writes its shards (slowed down) see no
    lost files: the check lists a shard's done file before its data files, which are written first."""
    shutil.copytree(data["store"], tmp_path / "w.zarr", ignore=shutil.ignore_patterns("masks"))
    store = tmp_path / "w.zarr"
    p = cli_process.start(["masks", "--dataset", "nuscenes", "--root", str(data["root"]), "--store", str(store),
                           "--generator", "slic", "--views-per-shard", "1"],
                          env={**os.environ, "SEGPREP_MASKS_SHARD_DELAY": "0.05"})
    seen = set()
    while p.poll() is None:
        if (store / "masks" / "zarr.json").is_file():
            seen.add(store_summary(open_store(store))["groups"]["masks"]["done"])
        time.sleep(0.005)
    out, err = p.communicate()
    assert p.returncode == 0, err
    assert len(seen - {0, 12}) >= 3, seen  # the readers saw the job part-way, several times
    assert store_summary(open_store(store))["groups"]["masks"]["done"] == 12


def test_groups_from_before_the_check_are_not_checked_and_continue(data, store):
    """A group written before `every_chunk_stored` may lack files of fill values only (SLIC's iou): not
    refused, and a run continues it (the attribute is not compared) without marking it."""
    m = zarr.open_group(str(store / "masks"), mode="r+")
    del m.attrs[EVERY_CHUNK_STORED]
    for name in ("iou", "stability"):
        shutil.rmtree(store / "masks" / name / "c")
    open_store(store)["masks"]
    r = ok(masks(store, data["root"], "--resume"))
    assert "12 skipped" in r.stdout
    assert EVERY_CHUNK_STORED not in zarr.open_group(str(store / "masks"), mode="r").attrs


# ---- a flipped bit: every chunk ends in a CRC-32C -------------------------------------------

def flip_byte(path: Path, at: int = 0) -> None:
    """Change one bit of a data file, in its compressed bytes (not the shard index at its end)."""
    data = bytearray(path.read_bytes())
    data[at % len(data)] ^= 0x04
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("file", ["views/K/c/0/0/0", "scans/num_points/c/0", "masks/segments/c/1/0/0",
                                  "rays/direction/c/2/0/0"])
def test_a_flipped_bit_in_any_group_is_found_by_inspect_verify(data, store, file):
    """zstd alone decodes most flipped bits into wrong data without a word; the CRC-32C after it fails, and
    `inspect --verify` reads every data file to name the corrupt one."""
    ok(segprep("inspect", store, "--verify"))
    flip_byte(store / file, at=20)
    group = file.split("/")[0]
    fix = ("rerun `segprep calib` with --overwrite, which also deletes the masks and rays" if group in ("views", "scans")
           else f"recompute it with `segprep {group} --overwrite`")
    line = one_line(segprep("inspect", store, "--verify"))
    assert line.startswith(f"error: {store}/{file}: corrupt (Stored and computed checksum do not match.") and \
        line.endswith(f"): copy the store again, or {fix}"), line


def test_a_command_reading_a_corrupt_chunk_says_so_in_one_line(data, store, tmp_path):
    """A read that does not name its array (here the calib table every command reads) still gives one line, exit
    2, naming the store and how to find the file; the rays group it did not get to stays as it was."""
    flip_byte(store / "views" / "T_lidar_cam" / "c" / "0" / "0" / "0", at=30)
    for args in (readers(store, data["root"], tmp_path / "run")["parallax"], ("rays", "--dataset", "nuscenes",
                 "--root", data["root"], "--store", store, "--resume")):
        line = one_line(segprep(*args))
        assert line.startswith(f"error: {store}: the store holds a corrupt data file (Stored and computed checksum "
                               "do not match.") and line.endswith(f"`segprep inspect {store} --verify` names it "
                                                                  "(then copy the store again, or recompute that "
                                                                  "group)"), line
    assert tree_digest(store / "rays") == data["rays"]


# ---- a damaged zarr.json (present, not JSON) -----------------------------------------------

@pytest.mark.parametrize("file", ["views/zarr.json", "views/K/zarr.json", "scans/num_points/zarr.json"])
def test_a_damaged_table_metadata_file_is_named_by_every_command(data, store, tmp_path, file):
    (store / file).write_text("garbage")
    table = file.split("/")[0]
    line = (f"error: {store}/{file}: cannot be read (JSONDecodeError: Expecting value: line 1 column 1 (char 0)); "
            + ("copy the store again, or " if file.count("/") > 1 else "")
            + "rerun `segprep calib` with --overwrite, which also deletes the masks and rays")
    for name, args in readers(store, data["root"], tmp_path / "run").items():
        assert one_line(segprep(*args)) == line, (name, table)
    assert one_line(masks(store, data["root"], "--resume")) == line


@pytest.mark.parametrize("group, file", [("masks", "zarr.json"), ("masks", "segments/zarr.json"),
                                         ("rays", "zarr.json"), ("rays", "uv/zarr.json")])
def test_a_damaged_group_metadata_file_is_named_and_overwrite_replaces_the_group(data, store, tmp_path, group, file):
    """As for a lost zarr.json: the group's readers and its --resume name the file; a command that does not read
    the group is not stopped by it (zarr's own listing would fail on it); --overwrite recomputes the group."""
    (store / group / file).write_text("garbage")
    line = (f"error: {store}/{group}/{file}: cannot be read (JSONDecodeError: Expecting value: line 1 column 1 "
            f"(char 0)); recompute it with `segprep {group} --overwrite`")
    run = masks if group == "masks" else rays
    assert one_line(run(store, data["root"], "--resume")) == line
    assert one_line(segprep("inspect", store)) == line
    if group == "masks":  # train --mode no-sam reads the rays only
        ok(segprep(*readers(store, data["root"], tmp_path / "run")["train"]))
    ok(run(store, data["root"], "--overwrite"))
    assert tree_digest(store / group) == data[group]
    ok(segprep("inspect", store, "--verify"))


@pytest.mark.parametrize("group", ["masks", "rays"])
def test_a_group_metadata_file_zarr_refuses_is_named_and_overwrite_replaces_it(data, store, group):
    """JSON, but not zarr metadata: the same, with zarr's reason."""
    (store / group / "zarr.json").write_text("{}")
    run = masks if group == "masks" else rays
    line = one_line(run(store, data["root"], "--resume"))
    assert line == (f"error: {store}/{group}/zarr.json: cannot be read (MetadataValidationError: Required key "
                    "'node_type' is missing from the provided metadata document.); recompute it with "
                    f"`segprep {group} --overwrite`")
    ok(run(store, data["root"], "--overwrite"))
    assert tree_digest(store / group) == data[group]


def test_an_empty_shard_file_is_lost_data(data, store):
    """zarr reads a 0-byte shard as fill values: the open check counts it as lost (the shard files it stats),
    `inspect --verify` reads every file and names any empty one."""
    (store / "rays" / "uv" / "c" / "1" / "0" / "0").write_bytes(b"")
    assert one_line(segprep("inspect", store)).startswith(f"error: {store}/rays/uv/c/1/0/0: missing (1 data file of "
                                                          "group rays is absent")
    ok(rays(store, data["root"], "--resume"))
    assert tree_digest(store / "rays") == data["rays"]
    (store / "rays" / "count" / "c" / "0").write_bytes(b"")  # a 1-D array's shards: listed, not stat'ed, on open
    assert one_line(segprep("inspect", store, "--verify")) == (
        f"error: {store}/rays/count/c/0: corrupt (empty file): copy the store again, or recompute it with "
        "`segprep rays --overwrite`")
