"""SemanticKITTI / ScribbleKITTI: synthetic writer (segprep.synth.kitti) and readers
(segprep.datasets.semantickitti). One dataset per format per module, 2 sequences x 2 scans at
half resolution."""

from __future__ import annotations

import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from segprep.datasets.semantickitti import ScribbleKittiReader, SemanticKittiReader, png_size
from segprep.errors import InputError
from segprep.geometry import invert_T, is_rotation, make_T, project, transform_points
from segprep.labels import IGNORE, raw_to_train
from segprep.synth import kitti
from segprep.synth.groundtruth import read_image_gt
from segprep.synth.kitti import write_kitti

SEED = 3
SCALE = 0.5
ARGS = dict(scans=2, sequences=2, seed=SEED, image_scale=SCALE)


@pytest.fixture(scope="module")
def skitti(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("semantickitti")
    write_kitti(root, **ARGS)
    return root


@pytest.fixture(scope="module")
def scribble(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scribblekitti")
    write_kitti(root, scribbles=True, **ARGS)
    return root


def parse_calib(path: Path) -> dict[str, np.ndarray]:
    """Independent calib.txt parser (3x4 matrices)."""
    out = {}
    for line in path.read_text().splitlines():
        key, rest = line.split(":")
        out[key] = np.array(rest.split(), dtype=np.float64).reshape(3, 4)
    return out


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# --- writer ----------------------------------------------------------------------------------
def test_writer_deterministic(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        d.mkdir()
        write_kitti(d, scans=1, sequences=1, seed=7, image_scale=0.25, scribbles=True)
    fa, fb = files(a), files(b)
    assert fa.keys() == fb.keys() and len(fa) > 8
    assert [k for k in fa if fa[k] != fb[k]] == []


def test_layout(skitti, scribble):
    for root, scrib in ((skitti, False), (scribble, True)):
        assert sorted(p.name for p in (root / "sequences").iterdir()) == ["00", "08"]
        for seq in ("00", "08"):
            d = root / "sequences" / seq
            expected = {"calib.txt", "poses.txt", "times.txt", "velodyne", "labels", "image_2"}
            if scrib and seq == "00":  # scribbles for train sequences only
                expected.add("scribbles")
            assert {p.name for p in d.iterdir()} == expected
            sub = ["velodyne", "labels", "image_2"] + (["scribbles"] if "scribbles" in expected else [])
            ext = {"velodyne": ".bin", "labels": ".label", "scribbles": ".label", "image_2": ".png"}
            for s in sub:
                assert sorted(p.name for p in (d / s).iterdir()) == [f"00000{i}{ext[s]}" for i in range(2)]
            W, H = kitti.image_size(seq)
            assert png_size(d / "image_2" / "000000.png") == (round(H * SCALE), round(W * SCALE))
            n = (d / "velodyne" / "000000.bin").stat().st_size
            assert n % 16 == 0 and 80_000 < n // 16 < 135_000  # HDL-64-like: ~120k points
            assert (d / "labels" / "000000.label").stat().st_size == n // 4
            assert (d / "times.txt").read_text() == "0.000000e+00\n1.000000e-01\n"
            for i in range(2):
                assert (root / "segprep_gt" / "sequences" / seq / "image_2" / f"00000{i}.semantic.png").is_file()
    pts = np.fromfile(skitti / "sequences/00/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
    assert np.isfinite(pts).all() and pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1
    assert np.linalg.norm(pts[:, :3], axis=1).max() <= 80.0 + 1e-3
    assert np.median(pts[:, 2]) < 0  # ground below the sensor, ~ -1.73 m
    assert abs(np.percentile(pts[:, 2], 5) + 1.73) < 0.3


# Published calib.txt of KITTI odometry: (image_2 (W, H), P2 row by row, P3[0, 3], Tr[:, 3]) per sequence.
PUBLISHED_CALIB = {
    "00": ((1241, 376), [[718.856, 0, 607.1928, 45.38225], [0, 718.856, 185.2157, -0.1130887], [0, 0, 1, 0.003779761]],
           -337.2877, [-1.198459927713e-02, -5.403984729748e-02, -2.921968648686e-01]),
    "08": ((1226, 370), [[707.0912, 0, 601.8873, 46.88783], [0, 707.0912, 183.1104, 0.1178601], [0, 0, 1, 0.006203223]],
           -333.4597, [-4.784029760483e-03, -7.337429464231e-02, -3.339968064433e-01]),
}


@pytest.mark.parametrize("seq", ["00", "08"])
def test_calib_format(skitti, seq):
    """Each sequence's calib.txt holds its own published values (scaled with the image): 08 is not 00's."""
    d = skitti / "sequences" / seq
    num = r"-?\d\.\d{12}e[+-]\d\d"
    lines = (d / "calib.txt").read_text().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["P0", "P1", "P2", "P3", "Tr"]
    for ln in lines:
        assert re.fullmatch(rf"(P[0-3]|Tr): {num}( {num}){{11}}", ln), ln
    c = parse_calib(d / "calib.txt")
    (W, H), P2, P3_03, Tr_t = PUBLISHED_CALIB[seq]
    S = np.diag([round(W * SCALE) / W, round(H * SCALE) / H, 1.0])
    np.testing.assert_allclose(c["P2"], S @ np.array(P2), rtol=1e-12, atol=1e-12)
    assert c["P3"][0, 3] == pytest.approx(P3_03 * S[0, 0])
    t2 = np.linalg.solve(c["P2"][:, :3], c["P2"][:, 3])
    assert 0.05 < t2[0] < 0.07 and np.abs(t2[1:]).max() < 0.01  # camera 2 is ~6 cm from cam0 along x (its left)
    R = c["Tr"][:, :3]
    assert is_rotation(R, tol=1e-9)
    assert np.abs(R - np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]])).max() < 0.011
    np.testing.assert_array_equal(c["Tr"][:, 3], Tr_t)
    for line in (d / "poses.txt").read_text().splitlines():
        assert re.fullmatch(r"-?\d\.\d{6}e[+-]\d\d( -?\d\.\d{6}e[+-]\d\d){11}", line), line


def test_scribbles(scribble):
    for i in range(2):
        full = np.fromfile(scribble / f"sequences/00/labels/00000{i}.label", dtype=np.uint32)
        scr = np.fromfile(scribble / f"sequences/00/scribbles/00000{i}.label", dtype=np.uint32)
        assert len(scr) == len(full)
        on = scr != 0
        assert 0.05 <= on.mean() <= 0.11
        assert (scr[on] == full[on]).all()  # a scribble keeps the point's label
        assert (raw_to_train("scribblekitti", scr[on] & 0xFFFF) != IGNORE).all()
        # contiguous runs along the scan order, not scattered points
        starts = np.count_nonzero(on[1:] & ~on[:-1]) + int(on[0])
        assert on.sum() / starts > 5


def test_scribble_dataset_matches_semantickitti(skitti, scribble):
    """Same arguments: the same scene; scribbles only add files."""
    for rel in ("sequences/00/velodyne/000001.bin", "sequences/08/labels/000000.label", "sequences/00/calib.txt"):
        assert (skitti / rel).read_bytes() == (scribble / rel).read_bytes()


# --- reader ----------------------------------------------------------------------------------
def test_reader_reads_what_was_written(skitti):
    r = SemanticKittiReader(skitti)
    assert (r.name, r.version, r.split) == ("semantickitti", None, "all")
    assert [s.id for s in r.scans] == ["00/000000", "00/000001", "08/000000", "08/000001"]
    for info in r.scans:
        seq, name = info.id.split("/")
        d = skitti / "sequences" / seq
        c = parse_calib(d / "calib.txt")
        assert info.lidar == f"sequences/{seq}/velodyne/{name}.bin"
        assert info.label == f"sequences/{seq}/labels/{name}.label"
        assert info.split == ("val" if seq == "08" else "train")
        assert info.timestamp_us == int(name) * 100_000 and info.token == ""
        (v,) = info.views
        assert (v.camera, v.image) == ("image_2", f"sequences/{seq}/image_2/{name}.png")
        assert v.hw == png_size(skitti / v.image) and v.t_cam_us == v.t_lidar_us == info.timestamp_us
        np.testing.assert_array_equal(v.K, c["P2"][:, :3])
        np.testing.assert_array_equal(v.T_lidar_cam, v.T_lidar_cam_lidar_time)
        assert is_rotation(v.T_lidar_cam[:3, :3])
        scan = r.load(info)
        pts = np.fromfile(d / "velodyne" / f"{name}.bin", dtype=np.float32).reshape(-1, 4)
        lab = np.fromfile(d / "labels" / f"{name}.label", dtype=np.uint32)
        assert scan.points.dtype == np.float32 and scan.points.shape == pts.shape
        np.testing.assert_array_equal(scan.points, pts)
        assert scan.raw_labels.dtype == np.int64
        np.testing.assert_array_equal(scan.raw_labels, lab & 0xFFFF)
        np.testing.assert_array_equal(scan.labels, raw_to_train("semantickitti", lab & 0xFFFF))
        assert r.num_points(info) == r.verify(info) == len(pts)
        np.testing.assert_array_equal(r.calib(seq)["P2"], c["P2"])
        np.testing.assert_array_equal(r.calib(seq)["Tr"], c["Tr"])
    assert len(set(np.unique(r.load(r.scans[0]).labels)) - {IGNORE}) >= 5


def test_reader_matches_world(skitti):
    """Points, labels and poses round-trip to the synthetic world's own output."""
    from segprep.synth.world import World

    r = SemanticKittiReader(skitti, split="train")
    world = World(seed=kitti._sequence_seed(SEED, 0), duration_s=2 * kitti.SCAN_PERIOD_S)
    Tr = r.calib("00")["Tr"]
    Tr4 = make_T(Tr[:, :3], Tr[:, 3])
    T_ego_lidar = make_T(np.eye(3), [0, 0, kitti.LIDAR_HEIGHT_M])
    T0, T1 = (world.ego_pose(t) @ T_ego_lidar for t in (0.0, 0.1))
    poses = r.lidar_poses("00")
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-5)
    np.testing.assert_allclose(poses[1], invert_T(T0) @ T1, atol=2e-5)
    got = r.load(r.scans[1])
    ref = world.lidar_scan(T1, kitti.ELEVATIONS_DEG, kitti.N_AZIMUTH, kitti.MAX_RANGE_M)
    order = kitti._scan_order(np.asarray(ref["points"], dtype=np.float64), np.asarray(ref["ring"]))
    np.testing.assert_allclose(got.points[:, :3], np.asarray(ref["points"])[order], atol=1e-5)
    np.testing.assert_array_equal(got.raw_labels, kitti.synth_to_raw("semantickitti", ref["material"])[order])
    # image_2 sits at the camera-2 pose: LiDAR -> cam0 (Tr) -> cam2 (t2)
    v = got.info.views[0]
    P2 = r.calib("00")["P2"]
    t2 = np.linalg.solve(P2[:, :3], P2[:, 3])
    np.testing.assert_allclose(invert_T(v.T_lidar_cam), make_T(np.eye(3), t2) @ Tr4, atol=1e-12)
    one = SemanticKittiReader(skitti, split="train", scans=[r.scans[1]])  # as viz opens a store's scan
    np.testing.assert_array_equal(one.lidar_poses("00"), poses)
    np.testing.assert_array_equal(one.calib("00")["P2"], P2)
    np.testing.assert_array_equal(one.load(r.scans[1]).points, got.points)


def test_splits(skitti):
    assert {s.id[:2] for s in SemanticKittiReader(skitti, split="train").scans} == {"00"}
    assert {s.id[:2] for s in SemanticKittiReader(skitti, split="val").scans} == {"08"}
    assert SemanticKittiReader(skitti, split="test").scans == []
    assert len(SemanticKittiReader(skitti, split="all").scans) == 4
    with pytest.raises(InputError, match=r"SemanticKITTI has no versions \(--version is for nuScenes\), got 'v1.0-mini'"):
        SemanticKittiReader(skitti, version="v1.0-mini")  # it would be ignored
    with pytest.raises(InputError, match="split"):
        SemanticKittiReader(skitti, split="mini")


def test_scribble_reader(scribble):
    r = ScribbleKittiReader(scribble)
    assert r.name == "scribblekitti"
    by_seq = {s.id: s for s in r.scans}
    assert by_seq["00/000000"].label == "sequences/00/scribbles/000000.label"
    assert by_seq["08/000001"].label == "sequences/08/labels/000001.label"
    tr = r.load(by_seq["00/000000"])
    full = np.fromfile(scribble / "sequences/00/labels/000000.label", dtype=np.uint32) & 0xFFFF
    on = tr.raw_labels != 0
    assert 0.05 <= on.mean() <= 0.11
    assert (tr.labels[~on] == IGNORE).all() and (tr.labels[on] != IGNORE).all()
    np.testing.assert_array_equal(tr.raw_labels[on], full[on])
    val = r.load(by_seq["08/000000"])
    np.testing.assert_array_equal(val.raw_labels,
                                  np.fromfile(scribble / "sequences/08/labels/000000.label", dtype=np.uint32) & 0xFFFF)
    assert (val.raw_labels != 0).mean() > 0.9
    assert [s.id[:2] for s in ScribbleKittiReader(scribble, split="val").scans] == ["08", "08"]
    # the SemanticKITTI reader of the same folder reads the dense labels
    assert SemanticKittiReader(scribble).scans[0].label == "sequences/00/labels/000000.label"


@pytest.mark.parametrize("dataset", ["skitti", "scribble"])
def test_projection_matches_ground_truth(request, dataset):
    """Headline: LiDAR points projected into image_2 land on their own surface."""
    root = request.getfixturevalue(dataset)
    r = SemanticKittiReader(root)  # dense labels for the check (scribble datasets have them too)
    total = agree = 0
    for info in r.scans:
        scan = r.load(info)
        (v,) = info.views
        X = scan.points[:, :3].astype(np.float64)
        uv, z = project(v.K, transform_points(invert_T(v.T_lidar_cam), X))
        # KITTI's own convention: x = P2 · Tr · X
        c = parse_calib(root / "sequences" / info.id[:2] / "calib.txt")
        Tr4 = make_T(c["Tr"][:, :3], c["Tr"][:, 3])
        x = np.concatenate([X, np.ones((len(X), 1))], axis=1) @ (c["P2"] @ Tr4).T
        front = z > 1
        np.testing.assert_allclose(x[front, :2] / x[front, 2:], uv[front], atol=1e-6)
        np.testing.assert_allclose(x[:, 2], z, atol=1e-9)
        H, W = v.hw
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        px = np.floor(uv[inside]).astype(np.int64)
        gt = read_image_gt(root, v.image)
        assert gt["semantic"].shape == (H, W)
        gd = gt["depth"][px[:, 1], px[:, 0]]
        visible = np.abs(z[inside] - gd) < 0.05 + 0.01 * gd
        assert visible.sum() > 0.5 * inside.sum() > 1000
        sem = gt["semantic"][px[:, 1], px[:, 0]][visible]
        total += visible.sum()
        agree += np.count_nonzero(sem == scan.raw_labels[inside][visible])
    assert agree / total >= 0.97, f"{agree}/{total} = {agree / total:.4f}"


# --- bad input -------------------------------------------------------------------------------
@pytest.fixture
def copy(skitti, tmp_path) -> Path:
    root = tmp_path / "kitti"
    shutil.copytree(skitti / "sequences", root / "sequences")
    return root


def _edit_calib(root: Path, fn) -> Path:
    path = root / "sequences/00/calib.txt"
    path.write_text("".join(fn(ln) for ln in path.read_text().splitlines(keepends=True)))
    return path


def _scale_tr(ln: str) -> str:
    if not ln.startswith("Tr:"):
        return ln
    v = np.array(ln.split()[1:], dtype=np.float64).reshape(3, 4)
    v[:, :3] *= 1.05
    return "Tr: " + " ".join("%.12e" % x for x in v.ravel()) + "\n"


def _zero_focal(ln: str) -> str:
    if not ln.startswith("P2:"):
        return ln
    v = ln.split()
    v[1] = "0.000000000000e+00"
    return " ".join(v) + "\n"


def test_bad_root(tmp_path):
    with pytest.raises(InputError, match="missing") as e:
        SemanticKittiReader(tmp_path / "nowhere")
    assert str(tmp_path / "nowhere") in str(e.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty") as e:
        SemanticKittiReader(tmp_path / "empty")
    assert str(tmp_path / "empty") in str(e.value)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "readme.txt").write_text("x")
    with pytest.raises(InputError, match="sequences"):
        ScribbleKittiReader(tmp_path / "other")
    (tmp_path / "other" / "sequences").mkdir()
    with pytest.raises(InputError, match="sequence folders"):
        SemanticKittiReader(tmp_path / "other")


@pytest.mark.parametrize(
    "case, rel, match",
    [
        ("no P2", "calib.txt", "P2"),
        ("no Tr", "calib.txt", "Tr"),
        ("bad Tr", "calib.txt", "orthonormal"),
        ("zero focal", "calib.txt", "P2"),
        ("poses lines", "poses.txt", r"3 line\(s\) for 2 scan\(s\)"),
        ("times lines", "times.txt", r"1 line\(s\) for 2 scan\(s\)"),
        ("no image", "image_2/000001.png", "missing"),
        ("no times", "times.txt", "missing"),
    ],
)
def test_bad_sequence_files(copy, case, rel, match):
    d = copy / "sequences/00"
    if case == "no P2":
        _edit_calib(copy, lambda ln: "" if ln.startswith("P2:") else ln)
    elif case == "no Tr":
        _edit_calib(copy, lambda ln: "" if ln.startswith("Tr:") else ln)
    elif case == "bad Tr":
        _edit_calib(copy, _scale_tr)
    elif case == "zero focal":
        _edit_calib(copy, _zero_focal)
    elif case == "poses lines":
        lines = (d / "poses.txt").read_text().splitlines(keepends=True)
        (d / "poses.txt").write_text("".join(lines + lines[:1]))
    elif case == "times lines":
        (d / "times.txt").write_text("0.000000e+00\n")
    elif case == "no image":
        (d / "image_2/000001.png").unlink()
    elif case == "no times":
        (d / "times.txt").unlink()
    with pytest.raises(InputError, match=match) as e:
        SemanticKittiReader(copy)
    assert e.value.path == str(d / rel)
    assert str(d / rel) in str(e.value)


def test_calib_txt_of_kitti_raw_and_with_comments_reads_the_same(copy):
    """KITTI raw's calib files carry a `calib_time: 09-Jan-2012 13:57:47` line, KITTI object's name Tr
    `Tr_velo_to_cam`; other keys (R0_rect: 9 numbers) and '#' comments are not read. The camera comes out the same."""
    before = SemanticKittiReader(copy).scans[0].views[0]
    _edit_calib(copy, lambda ln: ("calib_time: 09-Jan-2012 13:57:47\n# rectified, from the devkit\n"
                                  "R0_rect: 1 0 0 0 1 0 0 0 1\n" + ln) if ln.startswith("P0:")
                else ln.replace("Tr:", "Tr_velo_to_cam:"))
    after = SemanticKittiReader(copy).scans[0].views[0]
    np.testing.assert_array_equal(after.K, before.K)
    np.testing.assert_array_equal(after.T_lidar_cam, before.T_lidar_cam)


@pytest.mark.parametrize("again", ["P2:", "Tr_velo_to_cam:"])
def test_calib_txt_giving_a_matrix_twice_is_refused(copy, again):
    """Which of two P2 (or a Tr and a Tr_velo_to_cam) holds would be a guess: before, the last line won, silently."""
    path = _edit_calib(copy, lambda ln: ln + (ln.replace("Tr:", again) if ln.startswith(again[:2]) else ""))
    name = "P2" if again == "P2:" else r"Tr_velo_to_cam \(= Tr\)"
    with pytest.raises(InputError, match=rf"line \d+: {name} given again \(first on line \d+\)") as e:
        SemanticKittiReader(copy)
    assert e.value.path == str(path)


def test_a_test_sequence_without_images_is_named_as_one(copy):
    """Users often have image_2 for 00-10 only: --split all names the test sequence and the splits that skip it."""
    shutil.copytree(copy / "sequences/00", copy / "sequences/11")
    shutil.rmtree(copy / "sequences/11/image_2")
    with pytest.raises(InputError, match="11 is a test sequence, which --split train or val does not read"):
        SemanticKittiReader(copy, split="all")
    with pytest.raises(InputError, match=r"image missing \(every scan needs its image_2 image\)$"):
        SemanticKittiReader(copy, split="test")
    assert SemanticKittiReader(copy, split="train").scans
    assert SemanticKittiReader(copy, split="test", cameras=False).scans


def test_evaluating_on_a_split_not_on_disk_says_so(copy):
    """Without sequence 08 on disk, eval on val says the split has no scans, not that they lack labels."""
    from segprep.train.evaluate import labeled_split

    shutil.rmtree(copy / "sequences/08")
    with pytest.raises(InputError, match="split 'val' has no scans to evaluate on"):
        labeled_split("semantickitti", copy, None, "val")
    (copy / "sequences/00/labels/000000.label").unlink()
    (copy / "sequences/00/labels/000001.label").unlink()
    with pytest.raises(InputError, match="split 'train' has no labeled scans to evaluate on"):
        labeled_split("semantickitti", copy, None, "train")


def test_bad_point_and_label_files(copy):
    d = copy / "sequences/00"
    r = SemanticKittiReader(copy)
    info0, info1 = r.scans[0], r.scans[1]
    with open(d / "velodyne/000000.bin", "ab") as f:
        f.write(b"\0\0\0")
    for fn in (r.num_points, r.verify, r.load):
        with pytest.raises(InputError, match="multiple of 16") as e:
            fn(info0)
        assert e.value.path == str(d / "velodyne/000000.bin")
    lab = d / "labels/000001.label"
    good = lab.read_bytes()
    lab.write_bytes(good[:-8])
    for fn in (r.verify, r.load):
        with pytest.raises(InputError, match="labels for") as e:
            fn(info1)
        assert e.value.path == str(lab)
    lab.write_bytes(good)
    assert r.verify(info1) == r.num_points(info1)
    img = d / "image_2/000001.png"  # removed after indexing: verify stats it
    img.unlink()
    with pytest.raises(InputError, match="image missing") as e:
        r.verify(info1)
    assert e.value.path == str(img)


def test_non_finite_points_refused(copy):
    path = copy / "sequences/08/velodyne/000001.bin"
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    pts[5, 0] = np.nan
    pts[9, 3] = np.inf
    pts.tofile(path)
    r = SemanticKittiReader(copy, split="val")
    with pytest.raises(InputError, match="2 point") as e:
        r.load(r.scans[1])
    assert e.value.path == str(path)


def test_scribble_train_sequence_without_scribbles(scribble, tmp_path):
    root = tmp_path / "scr"
    shutil.copytree(scribble / "sequences", root / "sequences")
    shutil.rmtree(root / "sequences/00/scribbles")
    with pytest.raises(InputError, match="scribbles") as e:
        ScribbleKittiReader(root)
    assert e.value.path == str(root / "sequences/00/scribbles")
    assert len(ScribbleKittiReader(root, split="val").scans) == 2


# --- numbers and encodings of the text files -----------------------------------------------------
def _replace_value(path: Path, line: int, col: int, text: str) -> None:
    """Put `text` in place of number `col` of (1-based) `line` of a whitespace-separated text file."""
    lines = path.read_text().splitlines()
    v = lines[line - 1].split()
    v[col] = text
    lines[line - 1] = " ".join(v)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "rel, line, col, value, match",
    [
        ("times.txt", 1, 0, "nan", r"line 1: time is not finite \('nan'\)"),
        ("times.txt", 2, 0, "inf", r"line 2: time is not finite \('inf'\)"),
        ("times.txt", 2, 0, "-Infinity", r"line 2: time is not finite \('-Infinity'\)"),
        ("times.txt", 1, 0, "1e400", r"line 1: time is not finite \('1e400'\)"),  # past float64
        ("times.txt", 1, 0, "1e30", r"line 1: time is out of range \('1e30' s; \|t\| must be below 4.61e\+12 s\)"),
        ("times.txt", 2, 0, "-4.7e12", r"line 2: time is out of range \('-4.7e12' s"),  # int64 us would fit: not 2^62
        ("times.txt", 1, 0, "0.1s", r"line 1: not a number \('0.1s'\)"),
        ("poses.txt", 2, 4, "nan", r"line 2: pose is not finite \('nan'\)"),
        ("poses.txt", 1, 11, "1e999", r"line 1: pose is not finite \('1e999'\)"),
        ("calib.txt", 3, 1, "nan", r"line 3: P2 has a non-finite value \('nan'\)"),
        ("calib.txt", 5, 12, "-inf", r"line 5: Tr has a non-finite value \('-inf'\)"),
    ],
)
def test_non_finite_or_absurd_numbers_refused(copy, rel, line, col, value, match):
    path = copy / "sequences/00" / rel
    _replace_value(path, line, col, value)
    with pytest.raises(InputError, match=match) as e:
        SemanticKittiReader(copy)
    assert e.value.path == str(path)


def test_huge_tr_is_one_message_without_warnings(copy):
    path = copy / "sequences/00/calib.txt"
    _replace_value(path, 5, 1, "1e300")  # R R^T overflows
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning would be a second stderr line
        with pytest.raises(InputError, match=r"Tr rotation is not orthonormal \(max \|R R\^T - I\| = inf, det = "
                                             r"[-0-9.e+]+\)$") as e:
            SemanticKittiReader(copy)
    assert e.value.path == str(path)


def test_times_kept_in_any_sign_or_order_and_blank_lines_counted(copy):
    d = copy / "sequences/00"
    # nothing relies on the order (every scan's time is its own and its camera's): kept as given, rounded to
    # microseconds exactly as before (round(), half to even)
    for times in (["5.5e-06", "-2.5e-06"], ["0.0000045", "0.0000045"], ["1.0000005", "-3"]):
        (d / "times.txt").write_text(times[0] + "\n\n" + times[1] + "\n\n")
        r = SemanticKittiReader(copy, split="train")
        assert [s.timestamp_us for s in r.scans] == [round(float(t) * 1e6) for t in times]
        assert all(type(s.timestamp_us) is int for s in r.scans)
        assert all(v.t_cam_us == v.t_lidar_us == s.timestamp_us for s in r.scans for v in s.views)
    # the largest accepted time (just under 2^62 us) and the line numbers of the file, blank lines included
    (d / "times.txt").write_text("4.6e12\n\n\n0.1 0.2\n")
    with pytest.raises(InputError, match=r"line 4: expected 1 number\(s\), found 2"):
        SemanticKittiReader(copy)
    (d / "times.txt").write_text("4.6e12\n0\n")
    assert SemanticKittiReader(copy, split="train").scans[0].timestamp_us == 4_600_000_000_000_000_000


def test_real_kitti_times_parse_exactly(copy):
    d = copy / "sequences/00"
    (d / "times.txt").write_text("0.000000e+00\n1.036594e-01\n")  # sequence 00's first lines
    assert [s.timestamp_us for s in SemanticKittiReader(copy, split="train").scans] == [0, 103659]


@pytest.mark.parametrize("rel, where", [("calib.txt", "end"), ("times.txt", "end"), ("poses.txt", "middle")])
def test_text_files_that_are_not_utf8_refused(copy, rel, where):
    path = copy / "sequences/00" / rel
    data = path.read_bytes()
    at = len(data) if where == "end" else data.index(b"\n") + 3  # line 2, 3 bytes in
    path.write_bytes(data[:at] + b"\xff" + data[at:])
    line = data[:at].count(b"\n") + 1
    with pytest.raises(InputError) as e:
        SemanticKittiReader(copy)
    assert e.value.path == str(path)
    assert e.value.problem == f"not UTF-8 text (byte 0xff at offset {at}, line {line})"


def test_text_files_with_a_byte_order_mark_read(copy):
    before = SemanticKittiReader(copy, split="train")
    for rel in ("calib.txt", "times.txt", "poses.txt"):
        path = copy / "sequences/00" / rel
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())  # what some Windows editors save
    r = SemanticKittiReader(copy, split="train")
    assert [(s.id, s.timestamp_us) for s in r.scans] == [(s.id, s.timestamp_us) for s in before.scans]
    np.testing.assert_array_equal(r.scans[0].views[0].T_lidar_cam, before.scans[0].views[0].T_lidar_cam)
    assert r.calib("00").keys() == before.calib("00").keys()
    for key, m in before.calib("00").items():
        np.testing.assert_array_equal(r.calib("00")[key], m)
    np.testing.assert_array_equal(r.lidar_poses("00"), before.lidar_poses("00"))


@pytest.mark.parametrize("rel", ["velodyne/000001.bin", "labels/000001.label", "image_2/000001.png",
                                 "image_2/000000.png", "calib.txt", "poses.txt", "times.txt"])
def test_a_directory_in_place_of_a_file(copy, rel):
    """A directory where a data or text file should be is told as such, by the index or by every reader of the
    scan (before: its st_size, 4096 bytes, passed for 256 points or 1024 labels; calib.txt was "missing")."""
    path = copy / "sequences/00" / rel
    path.unlink()
    path.mkdir()
    try:
        r = SemanticKittiReader(copy, split="train")
    except InputError as e:  # the text files and the sequence's first image: read by the index
        assert (e.path, e.problem) == (str(path), "is a directory, not a file")
        return
    info = r.scans[1]
    calls = (r.num_points, r.verify, r.load) if rel.startswith("velodyne") else \
        (r.verify, r.load) if rel.startswith("labels") else (r.verify,)
    for fn in calls:
        with pytest.raises(InputError) as e:
            fn(info)
        assert (e.value.path, e.value.problem) == (str(path), "is a directory, not a file")


def test_a_directory_in_place_of_calib_txt_for_a_reader_given_its_scans(copy):
    scans = SemanticKittiReader(copy, split="train").scans
    path = copy / "sequences/00/calib.txt"
    path.unlink()
    path.mkdir()
    with pytest.raises(InputError) as e:
        SemanticKittiReader(copy, scans=scans).calib("00")
    assert (e.value.path, e.value.problem) == (str(path), "is a directory, not a file")
