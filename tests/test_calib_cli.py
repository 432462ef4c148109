"""`segprep synth` -> `calib` -> `inspect` through the real CLI, and calib's answer to bad input:
one line naming the file and the problem, exit code 2, no traceback, no store written."""

import json
import re
import shutil
from pathlib import Path

import cli_process
import numpy as np
import pytest


def segprep(*args, cwd=None):
    return cli_process.run(args, cwd=cwd)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    base = tmp_path_factory.mktemp("synth")
    for fmt in ("nuscenes", "semantickitti", "scribblekitti"):
        r = segprep("synth", "--format", fmt, "--out", base / fmt, "--scans", 2, "--image-scale", 0.25)
        assert r.returncode == 0, r.stderr
    return base


@pytest.mark.parametrize("fmt,views", [("nuscenes", 12), ("semantickitti", 2), ("scribblekitti", 2)])
def test_synth_calib_inspect(datasets, tmp_path, fmt, views):
    store = tmp_path / "s.zarr"
    r = segprep("calib", "--dataset", fmt, "--root", datasets / fmt, "--store", store)
    assert r.returncode == 0, r.stderr
    assert f"2 scans, {views} views" in r.stdout
    r = segprep("inspect", store)
    assert r.returncode == 0, r.stderr
    assert re.search(rf"views\s+{views} rows\s+complete {views}/{views} \(100.0 %\)", r.stdout)
    # rerunning is a no-op; another dataset's calib into this store is refused
    assert "unchanged" in segprep("calib", "--dataset", fmt, "--root", datasets / fmt, "--store", store).stdout
    other = "semantickitti" if fmt == "nuscenes" else "nuscenes"
    r = segprep("calib", "--dataset", other, "--root", datasets / other, "--store", store)
    assert r.returncode == 2 and f"holds dataset '{fmt}', not '{other}'" in r.stderr


def test_synth_is_deterministic_and_refuses_to_clobber(tmp_path):
    for d in ("a", "b"):
        assert segprep("synth", "--format", "semantickitti", "--out", tmp_path / d, "--scans", 1,
                       "--image-scale", 0.2).returncode == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert files and all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files)
    r = segprep("synth", "--format", "semantickitti", "--out", tmp_path / "a")
    assert r.returncode == 2 and "already exists" in r.stderr


def test_labeled_subset_and_split(datasets, tmp_path):
    store = tmp_path / "s.zarr"
    r = segprep("calib", "--dataset", "nuscenes", "--root", datasets / "nuscenes", "--store", store,
                "--split", "train", "--labeled-fraction", 0.5, "--split-seed", 1)
    assert r.returncode == 0 and "1 in the labeled subset" in r.stdout, r.stderr
    assert r.stderr == ""
    r = segprep("calib", "--dataset", "nuscenes", "--root", datasets / "nuscenes", "--store", tmp_path / "e.zarr",
                "--split", "train", "--labeled-fraction", 0.1)  # floor(0.1 * 2) = 0: written, and told
    assert r.returncode == 0 and "0 in the labeled subset" in r.stdout
    assert r.stderr == (f"warning: {tmp_path / 'e.zarr'}: the labeled subset is empty (floor(p * N) of the labeled "
                        "train scans, or no listed scan in the store): segprep train needs one\n")
    r = segprep("calib", "--dataset", "nuscenes", "--root", datasets / "nuscenes", "--store", store,
                "--split", "train", "--labeled-fraction", 1.0)  # another subset: the way that keeps masks and rays
    assert r.returncode == 2 and "for another labeled subset only, pass --labeled-fraction" in r.stderr
    r = segprep("calib", "--dataset", "nuscenes", "--root", datasets / "nuscenes", "--store", store,
                "--split", "train", "--labeled-fraction", 0.1)  # an empty subset, refused: no warning about it
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1 and "already holds a different" in r.stderr
    r = segprep("calib", "--dataset", "nuscenes", "--root", datasets / "nuscenes", "--store", tmp_path / "v.zarr",
                "--split", "val")
    assert r.returncode == 2 and "no scans" in r.stderr  # one synthetic scene: scene-0061 (train)


def _first(root: Path, pattern: str) -> Path:
    return sorted(root.glob(pattern))[0]


def _truncate(path: Path, nbytes: int):
    path.write_bytes(path.read_bytes()[:-nbytes])


def _nan_point(path: Path, fields: int):
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, fields)
    pts[3, 1] = np.nan
    pts.tofile(path)


def _drop_calib_key(key):
    def corrupt(root):
        calib = root / "sequences/00/calib.txt"
        calib.write_text("".join(ln for ln in calib.read_text().splitlines(True) if not ln.startswith(f"{key}:")))
        return calib
    return corrupt


def _corrupt_nuscenes_intrinsic(root):
    import json
    path = root / "v1.0-mini/calibrated_sensor.json"
    rows = json.loads(path.read_text())
    cam = next(r for r in rows if r["camera_intrinsic"])
    cam["camera_intrinsic"][0][0] = 0.0
    path.write_text(json.dumps(rows))
    return path


def _nonorthonormal_tr(root):
    calib = root / "sequences/00/calib.txt"
    lines = calib.read_text().splitlines()
    lines = [("Tr: " + " ".join(["1.1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])) if ln.startswith("Tr:") else ln
             for ln in lines]
    calib.write_text("\n".join(lines) + "\n")
    return calib


CORRUPTIONS = {
    # name: (format, corrupt(root) -> the file the error must name, expected problem regex)
    "root missing": ("nuscenes", lambda r: shutil.rmtree(r) or r, "does not exist"),
    "root empty": ("semantickitti", lambda r: [shutil.rmtree(p) for p in r.iterdir()] and r, "empty|no sequences"),
    "missing table": ("nuscenes", lambda r: (r / "v1.0-mini/ego_pose.json").unlink() or r / "v1.0-mini/ego_pose.json",
                      "missing nuScenes table ego_pose.json"),
    "pcd.bin size": ("nuscenes", lambda r: _truncate(p := _first(r, "samples/LIDAR_TOP/*.pcd.bin"), 7) or p,
                     "not a multiple of 20"),
    "lidarseg count": ("nuscenes", lambda r: _truncate(p := _first(r, "lidarseg/v1.0-mini/*.bin"), 3) or p,
                       "labels but .* points"),
    "missing image": ("nuscenes", lambda r: (p := _first(r, "samples/CAM_BACK/*.jpg")).unlink() or p, "image is missing"),
    "zero focal length": ("nuscenes", _corrupt_nuscenes_intrinsic, "focal length"),
    "non-finite nuscenes": ("nuscenes", lambda r: _nan_point(p := _first(r, "samples/LIDAR_TOP/*.pcd.bin"), 5) or p,
                            "non-finite"),
    "kitti bin size": ("semantickitti", lambda r: _truncate(p := _first(r, "sequences/00/velodyne/*.bin"), 5) or p,
                       "multiple of 16"),
    "kitti label count": ("semantickitti", lambda r: _truncate(p := _first(r, "sequences/00/labels/*.label"), 8) or p,
                          "label|points"),
    "kitti missing image": ("semantickitti", lambda r: (p := _first(r, "sequences/00/image_2/*.png")).unlink() or p,
                            "image|missing"),
    "calib without P2": ("semantickitti", _drop_calib_key("P2"), "P2"),
    "calib without Tr": ("semantickitti", _drop_calib_key("Tr"), "Tr"),
    "non-orthonormal Tr": ("semantickitti", _nonorthonormal_tr, "orthonormal|rotation|rigid"),
    "non-finite kitti": ("semantickitti", lambda r: _nan_point(p := _first(r, "sequences/00/velodyne/*.bin"), 4) or p,
                         "non-finite"),
}


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_bad_input_is_one_line_exit_2_and_writes_nothing(datasets, tmp_path, case):
    fmt, corrupt, problem = CORRUPTIONS[case]
    root = tmp_path / fmt
    shutil.copytree(datasets / fmt, root)
    named = corrupt(root)
    store = tmp_path / "s.zarr"
    r = segprep("calib", "--dataset", fmt, "--root", root, "--store", store)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("error: ") and str(named) in lines[0], lines[0]
    assert re.search(problem, lines[0]), lines[0]
    assert not store.exists() and not list(tmp_path.glob(".s.zarr*"))


def test_calib_never_replaces_the_dataset_or_a_folder_that_is_not_a_store(datasets, tmp_path):
    """--store equal to the root, or a folder holding it, and an existing folder or Zarr store that is not
    segprep's: one line, exit 2, with or without --overwrite, and every file stays. A segprep store and an empty
    folder are replaced."""
    import json

    data = tmp_path / "data"
    root = data / "nuscenes"
    shutil.copytree(datasets / "nuscenes", root)
    other = tmp_path / "mine"
    other.mkdir()
    (other / "thesis.tex").write_text("t")
    zarr_other = tmp_path / "other.zarr"
    zarr_other.mkdir()
    (zarr_other / "zarr.json").write_text(json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {}}))

    def files():
        return sorted((p, p.read_bytes()) for p in tmp_path.rglob("*") if p.is_file())

    before = files()
    for store, problem in ((root, "is or holds the dataset root"), (data, "is or holds the dataset root"),
                           (other, "is not a segprep store"), (zarr_other, "is not a segprep store")):
        for extra in ((), ("--overwrite",)):
            r = segprep("calib", "--dataset", "nuscenes", "--root", root, "--store", store, *extra)
            assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
            assert r.stderr.startswith(f"error: {store}: ") and problem in r.stderr, r.stderr
    assert files() == before
    empty = tmp_path / "empty"
    empty.mkdir()
    for store in (empty, empty):  # an empty folder, then the segprep store it became
        r = segprep("calib", "--dataset", "nuscenes", "--root", root, "--store", store, "--overwrite")
        assert r.returncode == 0, r.stderr
    assert (empty / "scans").is_dir()


def test_train_scans_without_labels_are_told(datasets, tmp_path):
    """Every train scan of these datasets has labels, so a missing label file (a partial download) is a
    warning naming the first such scan; the scan joins the unlabeled pool."""
    root = tmp_path / "k"
    shutil.copytree(datasets / "semantickitti", root)
    r = segprep("calib", "--dataset", "semantickitti", "--root", root, "--store", tmp_path / "a.zarr")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    (root / "sequences/00/labels/000001.label").unlink()
    r = segprep("calib", "--dataset", "semantickitti", "--root", root, "--store", tmp_path / "b.zarr")
    assert r.returncode == 0, r.stderr
    assert r.stderr == (f"warning: {root}: 1 of 2 train scans have no label file (first: scan 00/000001, "
                        "sequences/00/velodyne/000001.bin); they can only be unlabeled\n"), r.stderr
    assert "1 in the labeled subset" in r.stdout


def test_scans_lacking_a_camera_are_told(datasets, tmp_path):
    """Every nuScenes sample has all six cameras: a camera keyframe missing from sample_data is a warning naming
    the first such scan and camera; the scan's other views are kept."""
    root = tmp_path / "n"
    shutil.copytree(datasets / "nuscenes", root)
    table = root / "v1.0-mini" / "sample_data.json"
    records = json.loads(table.read_text())
    gone = next(r for r in records if r["is_key_frame"] and "/CAM_BACK/" in r["filename"])
    table.write_text(json.dumps([r for r in records if r is not gone]))
    lidar = next(r for r in records if r["sample_token"] == gone["sample_token"] and "LIDAR_TOP" in r["filename"])
    r = segprep("calib", "--dataset", "nuscenes", "--root", root, "--store", tmp_path / "a.zarr")
    assert r.returncode == 0 and "11 views" in r.stdout, r.stdout
    assert r.stderr == (f"warning: {root}: 1 of 2 scans lack a camera view the others have (first: scan "
                        f"{lidar['token']}, no CAM_BACK); their other views are kept\n"), r.stderr


def test_split_seed_without_a_fraction_is_refused(datasets, tmp_path):
    r = segprep("calib", "--dataset", "nuscenes", "--root", datasets / "nuscenes", "--store", tmp_path / "s.zarr",
                "--split-seed", 3)
    assert r.returncode == 2 and r.stderr == ("error: --split-seed seeds the --labeled-fraction draw: give "
                                              "--labeled-fraction too\n"), r.stderr
    assert not (tmp_path / "s.zarr").exists()


KITTI_1 = ("synth", "--format", "semantickitti", "--scans", 1, "--image-scale", 0.1)


def test_synth_overwrite_replaces_only_a_dataset_it_wrote(tmp_path):
    """--overwrite replaces a dataset synth wrote (its segprep_gt/ and only what synth writes), without following
    the links it holds; any other folder, a link, a file, or a dataset with somebody's file added is refused with
    one line, exit 2, every file kept (before: removed, whatever it was)."""
    def files():
        return sorted((p, p.read_bytes()) for p in tmp_path.rglob("*") if p.is_file())

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    added = tmp_path / "added"
    assert segprep(*KITTI_1, "--out", added).returncode == 0
    (added / "thesis.tex").write_text("precious")
    fake_gt = tmp_path / "fake_gt"  # segprep_gt/ must be the folder's own, not a link to a dataset's
    fake_gt.mkdir()
    (fake_gt / "thesis.tex").write_text("precious")
    (fake_gt / "segprep_gt").symlink_to(added / "segprep_gt")
    link = tmp_path / "link"
    link.symlink_to(added)
    a_file = tmp_path / "a_file"
    a_file.write_text("precious")
    before = files()
    for out, problem in ((mine, "is not a synthetic dataset (no segprep_gt/)"), (fake_gt, "is not a synthetic dataset"),
                         (added, "holds 'thesis.tex', which segprep synth does not write"),
                         (link, "is a symbolic link"), (a_file, "exists and is not a directory")):
        r = segprep(*KITTI_1, "--out", out, "--overwrite")
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert r.stderr.startswith(f"error: {out}: {problem}"), r.stderr
    assert files() == before and not list(tmp_path.glob(".*.build-*"))

    # a dataset synth wrote, holding links out of it (at the top and deeper): replaced, the links' targets kept
    fresh, ours = tmp_path / "fresh", tmp_path / "ours"
    assert segprep(*KITTI_1, "--out", fresh).returncode == 0
    assert segprep("synth", "--format", "nuscenes", "--scans", 1, "--image-scale", 0.1, "--out", ours).returncode == 0
    (ours / "samples").rename(tmp_path / "elsewhere")
    (ours / "samples").symlink_to(tmp_path / "elsewhere")
    (ours / "segprep_gt" / "mine").symlink_to(mine)
    r = segprep(*KITTI_1, "--out", ours, "--overwrite")
    assert r.returncode == 0, r.stderr
    assert (mine / "thesis.tex").read_text() == "precious" and any((tmp_path / "elsewhere").rglob("*.jpg"))
    listing = lambda d: sorted((p.relative_to(d), p.read_bytes()) for p in d.rglob("*") if p.is_file())  # noqa: E731
    assert listing(ours) == listing(fresh) and not any(p.is_symlink() for p in ours.rglob("*"))


def test_synth_into_the_current_directory(tmp_path):
    """`--out .` (and `a/..`) has no name to build the dataset beside: it is built beside the folder it names."""
    here = tmp_path / "here"
    here.mkdir()
    r = segprep(*KITTI_1, "--out", ".", cwd=here)
    assert r.returncode == 0 and (here / "segprep_gt").is_dir(), r.stderr
    (tmp_path / "a").mkdir()
    assert segprep(*KITTI_1, "--out", here / ".." / "a" / "..", "--overwrite").returncode == 2  # tmp_path: not synth's
    assert segprep(*KITTI_1, "--out", tmp_path / "a" / ".." / "here", "--overwrite").returncode == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "here"]


@pytest.mark.parametrize("fmt, args, problem", [
    ("semantickitti", ("--sequences", 30), "error: sequences must be in 1..11, got 30\n"),
    ("nuscenes", ("--sequences", 11), "error: sequences must be in 1..10 (the v1.0-mini scene names), got 11\n"),
    ("nuscenes", ("--seed", -1), "segprep synth: Invalid value for '--seed': "),
    ("semantickitti", ("--seed", -1), "segprep synth: Invalid value for '--seed': "),
])
def test_synth_settings_out_of_range_are_bad_input(tmp_path, fmt, args, problem):
    """One line, exit 2, nothing written (before: a ValueError, exit 1)."""
    r = segprep("synth", "--format", fmt, "--out", tmp_path / "d", "--scans", 1, "--image-scale", 0.1, *args)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith("error: ") and problem in r.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fmt", ["nuscenes", "semantickitti"])
@pytest.mark.parametrize("setting, value, problem", [
    ("seed", -1, "seed must be >= 0, got -1"), ("scans", 0, "scans must be >= 1, got 0"),
    ("sequences", 12, "sequences must be in 1..1"), ("image_scale", float("nan"), "image_scale must be a finite"),
    ("image_scale", 0.0, "image_scale must be a finite number > 0, got 0.0")])
def test_synthesize_refuses_settings_out_of_range_as_input_errors(tmp_path, fmt, setting, value, problem):
    """The library's range checks are InputErrors (the CLI's exit 2)."""
    from segprep.errors import InputError
    from segprep.synth import synthesize

    with pytest.raises(InputError, match=re.escape(problem)) as e:
        synthesize(fmt, tmp_path / "d", **{"scans": 1, "image_scale": 0.1, setting: value})
    assert e.value.path is None and list(tmp_path.iterdir()) == []


def test_a_version_for_kitti_is_refused_not_ignored(datasets, tmp_path):
    r = segprep("calib", "--dataset", "semantickitti", "--root", datasets / "semantickitti", "--store",
                tmp_path / "s.zarr", "--version", "v1.0-mini")
    assert r.returncode == 2 and r.stderr == ("error: SemanticKITTI has no versions (--version is for nuScenes), got "
                                              "'v1.0-mini'\n"), r.stderr
    assert not (tmp_path / "s.zarr").exists()


def test_negative_split_seed_is_a_usage_error(datasets, tmp_path):
    r = segprep("calib", "--dataset", "nuscenes", "--root", datasets / "nuscenes", "--store", tmp_path / "s.zarr",
                "--labeled-fraction", 0.5, "--split-seed", -1)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("error: ") and "segprep calib: Invalid value for '--split-seed': " in r.stderr, r.stderr
    assert not (tmp_path / "s.zarr").exists()
