"""Text inputs through the real CLI (calib, train): a non-finite or out-of-range number in KITTI's
times.txt / poses.txt / calib.txt or in a nuScenes timestamp, and a text file that is not UTF-8 (calib.txt,
times.txt, poses.txt, a nuScenes table, --labeled-list), are one line `error: <file>: <problem>`, exit
code 2, no traceback, and no store or run written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cli_process
import pytest


def segprep(*args, cwd):
    return cli_process.run(args, cwd=cwd)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("text-inputs")
    for fmt in ("semantickitti", "nuscenes"):
        r = segprep("synth", "--format", fmt, "--out", fmt, "--scans", 2, "--image-scale", 0.25, cwd=base)
        assert r.returncode == 0, r.stderr
    r = segprep("calib", "--dataset", "semantickitti", "--root", "semantickitti", "--store", "k.zarr", cwd=base)
    assert r.returncode == 0, r.stderr
    return base


def refused(r) -> str:
    """The one stderr line of a refused command: exit code 2, no traceback, nothing else said."""
    assert "Traceback" not in r.stdout + r.stderr, r.stderr
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def _append(path: Path, data: bytes) -> None:
    path.write_bytes(path.read_bytes() + data)


def _kitti_times(text: str):
    return lambda root: (root / "sequences/00/times.txt").write_text(text)


def _nus_timestamp(root: Path) -> None:
    path = root / "v1.0-mini/sample_data.json"
    rows = json.loads(path.read_text())
    rec = next(r for r in rows if r["is_key_frame"] and r["filename"].startswith("samples/LIDAR_TOP/"))
    rec["timestamp"] = float("inf")  # json writes Infinity, which Python's json reads back
    path.write_text(json.dumps(rows))


CALIB_CASES = {
    # case: (dataset, damage(root), file the line names (relative to the root), problem)
    "times nan": ("semantickitti", _kitti_times("nan\n0.1\n"), "sequences/00/times.txt",
                  "line 1: time is not finite ('nan')"),
    "times inf": ("semantickitti", _kitti_times("0\ninf\n"), "sequences/00/times.txt",
                  "line 2: time is not finite ('inf')"),
    "times 1e30": ("semantickitti", _kitti_times("1e30\n0.1\n"), "sequences/00/times.txt",
                   "line 1: time is out of range ('1e30' s; |t| must be below 4.61e+12 s)"),
    "calib.txt not UTF-8": ("semantickitti", lambda r: _append(r / "sequences/00/calib.txt", b"\xff"),
                            "sequences/00/calib.txt", "not UTF-8 text (byte 0xff at offset {size}, line 6)"),
    "times.txt not UTF-8": ("semantickitti", lambda r: _append(r / "sequences/00/times.txt", b"\xff"),
                            "sequences/00/times.txt", "not UTF-8 text (byte 0xff at offset {size}, line 3)"),
    "poses.txt not UTF-8": ("semantickitti", lambda r: _append(r / "sequences/00/poses.txt", b"\xff"),
                            "sequences/00/poses.txt", "not UTF-8 text (byte 0xff at offset {size}, line 3)"),
    "nuScenes timestamp Infinity": ("nuscenes", _nus_timestamp, "v1.0-mini/sample_data.json",
                                    "sample_data {token}: timestamp inf is not an integer (microseconds)"),
}


@pytest.mark.parametrize("case", CALIB_CASES)
def test_calib_refuses_bad_text_input(datasets, tmp_path, case):
    fmt, damage, rel, problem = CALIB_CASES[case]
    shutil.copytree(datasets / fmt, tmp_path / fmt, ignore=shutil.ignore_patterns("segprep_gt"))
    size = (tmp_path / fmt / rel).stat().st_size  # the offset of a byte appended to it
    damage(tmp_path / fmt)
    if "{token}" in problem:
        rows = json.loads((tmp_path / fmt / rel).read_text())
        token = next(r["token"] for r in rows if r["timestamp"] == float("inf"))
        problem = problem.format(token=token)
    r = segprep("calib", "--dataset", fmt, "--root", fmt, "--store", "s.zarr", cwd=tmp_path)
    assert refused(r) == f"error: {fmt}/{rel}: {problem.format(size=size)}"
    assert not (tmp_path / "s.zarr").exists()


@pytest.mark.parametrize("command", ["calib", "train"])
def test_labeled_list_not_utf8(datasets, tmp_path, command):
    lst = tmp_path / "list.txt"
    lst.write_bytes(b"sequences/00/velodyne/000000.bin\n\xff\n")
    root = datasets / "semantickitti"
    if command == "calib":
        args = ("calib", "--dataset", "semantickitti", "--root", root, "--store", "s.zarr", "--labeled-list", "list.txt")
        out = tmp_path / "s.zarr"
    else:
        args = ("train", "--dataset", "semantickitti", "--root", root, "--store", datasets / "k.zarr", "--out", "run",
                "--mode", "sup-only", "--max-steps", 1, "--labeled-list", "list.txt")
        out = tmp_path / "run"
    line = refused(segprep(*args, cwd=tmp_path))
    assert line.startswith("error: ") and line.endswith("list.txt: not UTF-8 text (byte 0xff at offset 33, line 2)")
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("fmt, rel, options", [
    ("semantickitti", "sequences/00/velodyne/000001.bin", ()),
    ("semantickitti", "sequences/00/velodyne/000001.bin", ("--no-check-points",)),
    ("semantickitti", "sequences/00/labels/000001.label", ()),
    ("semantickitti", "sequences/00/calib.txt", ()),
    ("nuscenes", "lidar", ("--no-check-points",))])
def test_calib_refuses_a_directory_in_place_of_a_file(datasets, tmp_path, fmt, rel, options):
    """Before: exit 1 "Is a directory" (a KITTI scan read), or, with --no-check-points, a store recording 256
    points for it (its st_size, 4096 bytes); "1024 labels for N points"; calib.txt "missing"; nuScenes "size 4096
    bytes is not a multiple of 20"."""
    shutil.copytree(datasets / fmt, tmp_path / fmt, ignore=shutil.ignore_patterns("segprep_gt"))
    if rel == "lidar":
        rel = "samples/LIDAR_TOP/" + sorted(p.name for p in (tmp_path / fmt / "samples/LIDAR_TOP").iterdir())[0]
    path = tmp_path / fmt / rel
    path.unlink()
    path.mkdir()
    r = segprep("calib", "--dataset", fmt, "--root", fmt, "--store", "s.zarr", *options, cwd=tmp_path)
    assert refused(r) == f"error: {fmt}/{rel}: is a directory, not a file"
    assert not (tmp_path / "s.zarr").exists()
