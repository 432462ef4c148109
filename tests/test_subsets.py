"""Labeled subsets: seeded draws and LaserMix-style list files."""

import math

import pytest

from segprep.datasets.records import ScanInfo
from segprep.datasets.subsets import labeled_ids
from segprep.errors import InputError


def _scans(n_train=20, n_val=5, kitti=False):
    out = []
    for i in range(n_train + n_val):
        split = "train" if i < n_train else "val"
        sid = f"{0 if split == 'train' else 8:02d}/{i:06d}" if kitti else f"sd{i:04d}"
        out.append(ScanInfo(id=sid, lidar=f"{sid}.bin", label=f"{sid}.label", split=split, timestamp_us=i,
                            token="" if kitti else f"sample{i:04d}"))
    return out


@pytest.mark.parametrize("p", [0.01, 0.1, 0.5, 1.0])
def test_fraction_draws_floor_of_train_only(p):
    scans = _scans()
    ids = labeled_ids(scans, fraction=p, seed=3)
    assert len(ids) == math.floor(p * 20)
    assert all(s.split == "train" for s in scans if s.id in ids)


def test_draw_is_seeded():
    scans = _scans()
    assert labeled_ids(scans, fraction=0.3, seed=1) == labeled_ids(scans, fraction=0.3, seed=1)
    assert labeled_ids(scans, fraction=0.3, seed=1) != labeled_ids(scans, fraction=0.3, seed=2)


def test_default_is_every_labeled_train_scan():
    scans = _scans()
    assert labeled_ids(scans) == {s.id for s in scans if s.split == "train"}


def test_nuscenes_list_of_sample_tokens(tmp_path):
    f = tmp_path / "nusc_1pct.txt"
    f.write_text("sample0003\nsample0007\n\n")
    assert labeled_ids(_scans(), list_file=f) == {"sd0003", "sd0007"}


def test_nuscenes_list_of_lidar_sample_data_tokens(tmp_path):
    """segprep's own scan id (scans/id in the store) is the LIDAR_TOP sample_data token: a list of those works too."""
    f = tmp_path / "ids.txt"
    f.write_text("sd0003\nsample0007\n")
    assert labeled_ids(_scans(), list_file=f) == {"sd0003", "sd0007"}


def test_a_pickle_is_told_it_is_not_a_list(tmp_path):
    """LaserMix ships nuScenes splits as mmdetection3d info pickles: say what a list is, not "not UTF-8"."""
    import pickle

    f = tmp_path / "nuscenes_infos_train.10.pkl"
    f.write_bytes(pickle.dumps({"infos": []}))
    with pytest.raises(InputError, match=r"is a pickle \(mmdetection3d infos\?\): a labeled list is a text file"):
        labeled_ids(_scans(), list_file=f)


def test_kitti_list_of_scan_paths(tmp_path):
    f = tmp_path / "semantickitti_10.txt"
    f.write_text("sequences/00/velodyne/000002.bin\n/data/kitti/dataset/sequences/00/velodyne/000011.bin\n")
    assert labeled_ids(_scans(kitti=True), list_file=f) == {"00/000002", "00/000011"}


def test_a_kitti_path_names_its_sequence_folder_whole(tmp_path):
    """sequences/100/... is no scan of sequence 00 (the pattern matched the folder's last two digits)."""
    f = tmp_path / "l.txt"
    f.write_text("sequences/100/velodyne/000002.bin\n")
    with pytest.raises(InputError, match=r"l.txt: 1 entries are not train scans .*'sequences/100/velodyne/000002.bin'"):
        labeled_ids(_scans(kitti=True), list_file=f)
    f.write_text("00/000002\n")
    assert labeled_ids(_scans(kitti=True), list_file=f) == {"00/000002"}


def test_entries_naming_a_scan_twice_are_told(tmp_path):
    from segprep.errors import SegprepWarning

    f = tmp_path / "l.txt"
    f.write_text("sequences/00/velodyne/000002.bin\n00/000002\n00/000003\n")
    with pytest.warns(SegprepWarning, match="l.txt: 1 entries name a scan listed before; the labeled subset has 2 "
                                            "scans, not 3"):
        assert labeled_ids(_scans(kitti=True), list_file=f) == {"00/000002", "00/000003"}


def test_list_naming_a_val_scan_is_refused(tmp_path):
    f = tmp_path / "bad.txt"
    f.write_text("sample0003\nsample0022\n")
    with pytest.raises(InputError, match="bad.txt: 1 entries are not train scans"):
        labeled_ids(_scans(), list_file=f)


def test_bad_fraction_and_both_options(tmp_path):
    with pytest.raises(InputError, match="labeled-fraction"):
        labeled_ids(_scans(), fraction=1.5)
    with pytest.raises(InputError, match="not both"):
        labeled_ids(_scans(), fraction=0.1, list_file=tmp_path / "x")
    with pytest.raises(InputError, match="--split-seed must be >= 0, got -1"):
        labeled_ids(_scans(), fraction=0.1, seed=-1)


def test_list_that_is_not_utf8_is_refused_naming_the_byte(tmp_path):
    f = tmp_path / "latin1.txt"
    f.write_bytes("sample0003\nsample0007 # réf\n".encode("latin-1"))  # é is 0xe9 in Latin-1
    at = f.read_bytes().index(b"\xe9")
    with pytest.raises(InputError) as e:
        labeled_ids(_scans(), list_file=f)
    assert e.value.path == str(f)
    assert e.value.problem == f"not UTF-8 text (byte 0xe9 at offset {at}, line 2)"


def test_list_with_a_byte_order_mark_and_crlf(tmp_path):
    f = tmp_path / "windows.txt"
    f.write_bytes(b"\xef\xbb\xbfsequences\\00\\velodyne\\000002.bin\r\n00/000011\r\n")
    assert labeled_ids(_scans(kitti=True), list_file=f) == {"00/000002", "00/000011"}


def test_missing_or_unreadable_list(tmp_path):
    with pytest.raises(InputError) as e:
        labeled_ids(_scans(), list_file=tmp_path / "none.txt")
    assert e.value.path == str(tmp_path / "none.txt")
    assert e.value.problem == "cannot read the labeled list (No such file or directory)"
    with pytest.raises(InputError, match=r"cannot read the labeled list \(Is a directory\)"):
        labeled_ids(_scans(), list_file=tmp_path)
