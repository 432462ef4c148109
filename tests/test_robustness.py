"""Robustness matrix (issue 6 section 3): every command against bad input and faults, through the real CLI.

Each case runs `python -m segprep <command> ...` in a subprocess against one (command, fault) pair and
asserts what a user can rely on:

- exit code 2 and ONE line on stderr, `error: <file>: <problem>`, when the input is wrong or unusable as
  given: a missing, empty, truncated or corrupt file, a label count that does not match its scan, an
  impossible calibration, a store of another dataset or schema version, an output that already exists,
  an output location this user cannot write (permission denied / read-only file system: the remedy is
  another --out / --store, like any other bad argument), a shard that another writer holds;
- exit code 1 and ONE line `error: <file>: <problem>` when the environment fails while writing (disk
  full, file size limit, I/O error): the same command succeeds once the machine is fixed;
- never a traceback (and no other stderr line);
- the store / output is either unchanged (every file hashed before and after; lock files under
  STORE/.segprep/locks are not data and are left out) or, for an interrupted masks / rays job (SIGKILL,
  full disk, bad image met mid-run), resumable: `--resume` completes it to the bytes of an
  uninterrupted run.

Faults: a full disk is a file size limit (RLIMIT_FSIZE in the child; CPython ignores SIGXFSZ, so writes
fail with EFBIG); a read-only directory is chmod a-w, and when the tests run as root the child drops
CAP_DAC_OVERRIDE (cli_process.drop_dac_override) so that the permission bits apply to it (skipped, with the
reason, where that is impossible). Commands run through tests/cli_process.py (forks of a pre-imported
server; SEGPREP_TEST_FRESH_PROCESS=1 for fresh interpreters).

Data (built once per session, shared by xdist workers under a file lock): synthetic nuScenes and
SemanticKITTI (1 sequence x 2 scans, image scale 0.25), their calib stores, a masks reference (SLIC, 2 views
per shard), a rays reference (min-cover, 2 views per shard, no masks) and a one-step sup-only run.
Cases that damage data work on copies.

Set SEGPREP_ROBUSTNESS_REPORT=FILE to append one JSON line per case (command, fault, exit code, stderr
line, store state) -- the source of the matrix table in the README.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cli_process
import numpy as np
import pytest
from shared import built_once

VIEWS = 12  # 2 scans x 6 cameras
PER_SHARD = 2  # views per Zarr shard in every masks / rays run here: 6 shards
TRAIN = ("--mode", "sup-only", "--max-steps", 1, "--epochs", 1, "--width", 4, "--max-points", 1500,
         "--threads", 1)


# ---- running the CLI -------------------------------------------------------------------------------

def segprep(*args, env=None, fsize: int | None = None, read_only: bool = False, wait=True, timeout=240):
    """`python -m segprep ARGS` in a child process (cli_process); `fsize`: a file size limit (full disk);
    `read_only`: run so that chmod a-w directories cannot be written even by root."""
    e = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    e.pop("SEGPREP_DEBUG", None)
    p = cli_process.start(args, env=e, fsize=fsize, drop_dac=read_only and fsize is None)
    if not wait:
        return p
    return finish(p, timeout)


def finish(p, timeout=240):
    out, err = p.communicate(timeout=timeout)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def ok(r):
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def one_line(r, code: int) -> str:
    """The single stderr line of a refused / failed command, checked: exit code, `error: `, no traceback."""
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    assert r.returncode == code, f"exit {r.returncode}, expected {code}: {r.stderr}"
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


_readonly_probe: tuple[bool, str] | None = None


def read_only_works(tmp: Path) -> tuple[bool, str]:
    """Whether a child process can be kept from writing a chmod a-w directory (root: needs CAP_SETPCAP)."""
    global _readonly_probe
    if _readonly_probe is None:
        d = tmp / "ro-probe"
        d.mkdir()
        d.chmod(0o555)
        try:
            preexec = cli_process.drop_dac_override if os.geteuid() == 0 else None
            r = subprocess.run([sys.executable, "-c", f"open({str(d / 'x')!r}, 'w')"], capture_output=True,
                               preexec_fn=preexec, check=False)
            _readonly_probe = ((r.returncode != 0), "running as root and cannot drop CAP_DAC_OVERRIDE: "
                                                    "chmod does not stop this process from writing")
        except (OSError, subprocess.SubprocessError) as e:
            _readonly_probe = (False, f"cannot make a read-only directory for a child process ({e})")
        finally:
            d.chmod(0o755)
    return _readonly_probe


@contextmanager
def chmod_read_only(*paths: Path):
    """chmod a-w every directory and file under `paths` (restored afterwards)."""
    modes = {}
    for base in paths:
        for p in [base, *base.rglob("*")] if base.is_dir() else [base]:
            if p.is_symlink():
                continue
            modes[p] = p.stat().st_mode
    try:
        for p, m in modes.items():
            p.chmod(stat.S_IMODE(m) & ~0o222)
        yield
    finally:
        for p, m in modes.items():
            p.chmod(stat.S_IMODE(m))


# ---- store / output state -------------------------------------------------------------------------

def _not_data(rel: Path) -> bool:
    """Lock files (and the empty work directories) of sharded writers: not part of a store's data."""
    parts = rel.parts
    return ".segprep" in parts and (parts[-1] in (".segprep", "tmp", "locks") or "locks" in parts[:-1])


def snapshot(*paths: Path) -> dict[str, str]:
    """sha256 of every file (and the set of directories) under `paths`, lock files left out."""
    out = {}
    for base in map(Path, paths):
        if not base.exists():
            out[str(base)] = "<absent>"
            continue
        entries = [base, *base.rglob("*")] if base.is_dir() else [base]
        for p in sorted(entries):
            rel = p.relative_to(base.parent)
            if _not_data(rel):
                continue
            out[str(rel)] = "<dir>" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def digest(store: Path, group: str) -> str:
    """sha256 over every file (relative path and bytes) of one group directory of a store."""
    h = hashlib.sha256()
    base = Path(store) / group
    for f in sorted(p for p in base.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(base)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def leftovers(*paths: Path) -> list[Path]:
    """Temporary files / directories of atomic writes left behind under `paths`."""
    found = []
    for base in map(Path, paths):
        if base.exists():
            found += [p for p in base.rglob("*") if re.search(r"\.segprep-tmp-|\.tmp-\d|^\.tmp-|\.build-|\.partial$", p.name)
                      or (p.parent.name == "tmp" and p.parent.parent.name == ".segprep")]
    return found


# ---- shared data ------------------------------------------------------------------------------------

def masks_args(store, root, *extra):
    return ("masks", "--dataset", "nuscenes", "--root", root, "--store", store, "--generator", "slic",
            "--views-per-shard", PER_SHARD, *extra)


def rays_args(store, root, *extra):
    return ("rays", "--dataset", "nuscenes", "--root", root, "--store", store, "--views-per-shard", PER_SHARD,
            *extra)


def build_data(base: Path) -> None:
    n, k = base / "n", base / "k"
    ok(segprep("synth", "--format", "nuscenes", "--out", n, "--scans", 2, "--image-scale", 0.25))
    ok(segprep("synth", "--format", "semantickitti", "--out", k, "--scans", 2, "--image-scale", 0.25))
    ok(segprep("calib", "--dataset", "nuscenes", "--root", n, "--store", base / "n.zarr"))
    ok(segprep("calib", "--dataset", "semantickitti", "--root", k, "--store", base / "k.zarr"))
    shutil.copytree(base / "n.zarr", base / "masks.zarr")
    shutil.copytree(base / "n.zarr", base / "rays.zarr")
    procs = [segprep(*masks_args(base / "masks.zarr", n), wait=False),
             segprep(*rays_args(base / "rays.zarr", n), wait=False),
             segprep("train", "--dataset", "nuscenes", "--root", n, "--store", base / "n.zarr", "--out", base / "run",
                     *TRAIN, wait=False)]
    for p in procs:
        ok(finish(p))
    refs = {"masks": digest(base / "masks.zarr", "masks"), "rays": digest(base / "rays.zarr", "rays")}
    (base / "refs.json").write_text(json.dumps(refs))


@dataclass(frozen=True)
class Data:
    base: Path
    refs: dict

    n = property(lambda self: self.base / "n")
    k = property(lambda self: self.base / "k")
    n_store = property(lambda self: self.base / "n.zarr")
    k_store = property(lambda self: self.base / "k.zarr")
    masks_store = property(lambda self: self.base / "masks.zarr")
    rays_store = property(lambda self: self.base / "rays.zarr")
    run = property(lambda self: self.base / "run")


@pytest.fixture(scope="session")
def data(tmp_path_factory) -> Data:
    base = built_once(tmp_path_factory, "segprep-robustness-data", build_data)
    return Data(base, json.loads((base / "refs.json").read_text()))


# ---- the matrix -------------------------------------------------------------------------------------

@dataclass
class Expect:
    """What one case runs and what it must give."""

    args: tuple
    code: int
    file: Path  # the file (or directory) the error line must name
    problem: str  # regex the error line must match
    watch: list[Path]  # every file under these must be unchanged ...
    state: str = "unchanged"  # ... "unchanged" | "resumable" | "nothing saved" (no temporaries; `after` checks)
    fsize: int | None = None
    read_only: list[Path] = field(default_factory=list)  # chmod a-w during the run
    after: Callable[[], None] | None = None  # the resumable check (fix the fault, resume, compare)


@dataclass
class Ctx:
    data: Data
    tmp: Path

    def copy(self, src: Path, name: str | None = None) -> Path:
        dst = self.tmp / (name or src.name)
        shutil.copytree(src, dst, symlinks=True)
        return dst


CASES: dict[str, Callable[[Ctx], Expect]] = {}


def case(command: str, fault: str):
    def register(fn):
        CASES[f"{command} | {fault}"] = fn
        return fn
    return register


# ---- corruptions ------------------------------------------------------------------------------------

def first(root: Path, pattern: str) -> Path:
    return min(root.glob(pattern))


def truncate(path: Path, nbytes: int) -> Path:
    path.write_bytes(path.read_bytes()[:-nbytes])
    return path


def empty(path: Path) -> Path:
    path.write_bytes(b"")
    return path


def garbage(path: Path) -> Path:
    path.write_bytes(b"this is not what it should be\n" * 20)
    return path


def nus_scan(root: Path, i: int = 0) -> Path:
    """The LIDAR_TOP file of keyframe scan i (sorted by timestamp = file name)."""
    return sorted((root / "samples/LIDAR_TOP").glob("*.pcd.bin"))[i]


def nus_lidarseg(root: Path, scan: Path) -> Path:
    rows = json.loads((root / "v1.0-mini/sample_data.json").read_text())
    token = next(r["token"] for r in rows if r["filename"] == str(scan.relative_to(root)))
    seg = json.loads((root / "v1.0-mini/lidarseg.json").read_text())
    return root / next(r["filename"] for r in seg if r["sample_data_token"] == token)


def view_image(store: Path, root: Path, i: int) -> Path:
    import zarr

    return root / str(zarr.open_group(str(store / "views"), mode="r")["image"][i])


def nus_table(root: Path, name: str, edit: Callable[[list], None]) -> Path:
    path = root / f"v1.0-mini/{name}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))
    return path


def zero_focal_nuscenes(root: Path) -> Path:
    def edit(rows):
        next(r for r in rows if r["camera_intrinsic"])["camera_intrinsic"][0][0] = 0.0
    return nus_table(root, "calibrated_sensor", edit)


def non_unit_rotation_nuscenes(root: Path) -> Path:
    def edit(rows):
        r = next(r for r in rows if r["camera_intrinsic"])
        r["rotation"] = [v * 1.1 for v in r["rotation"]]  # a quaternion of norm 1.1: not a rotation
    return nus_table(root, "calibrated_sensor", edit)


def kitti_calib(root: Path, key: str, values: list[float]) -> Path:
    path = root / "sequences/00/calib.txt"
    lines = [f"{key}: " + " ".join(map(str, values)) if ln.startswith(f"{key}:") else ln
             for ln in path.read_text().splitlines()]
    path.write_text("\n".join(lines) + "\n")
    return path


def kitti_p2(root: Path) -> list[float]:
    line = next(ln for ln in (root / "sequences/00/calib.txt").read_text().splitlines() if ln.startswith("P2:"))
    return [float(v) for v in line.split()[1:]]


def set_root_attr(store: Path, key: str, value) -> None:
    path = store / "zarr.json"
    meta = json.loads(path.read_text())
    meta["attributes"]["segprep"][key] = value
    path.write_text(json.dumps(meta, indent=2))


def other_schema(ctx: Ctx, src: Path | None = None) -> Path:
    store = ctx.copy(src or ctx.data.n_store, "old.zarr")
    set_root_attr(store, "schema_version", 999)
    return store


def other_dataset(ctx: Ctx) -> Path:
    return ctx.copy(ctx.data.k_store, "kitti.zarr")


def edited_after_calib(ctx: Ctx, column: str, view: int = 3) -> Path:
    """A copy of the calib store whose views/<column> row `view` no longer is a camera: zero focal length
    (K) or a transform scaled by 2 (T_*): what calib refuses, written into the store behind its back."""
    import zarr

    store = ctx.copy(ctx.data.n_store, "edited.zarr")
    a = zarr.open_group(str(store), mode="r+")["views"][column]
    row = a[view]
    if column == "K":
        row[0, 0] = 0.0
    else:
        row[:3, :3] *= 2.0
    a[view] = row
    return store


# ---- synth -------------------------------------------------------------------------------------------

SYNTH = ("synth", "--format", "nuscenes", "--scans", 1, "--image-scale", 0.1)


@case("synth", "output exists")
def _(ctx):
    out = ctx.tmp / "out" / "ds"
    out.mkdir(parents=True)
    (out / "keep.txt").write_text("mine\n")
    return Expect((*SYNTH, "--out", out), 2, out, "already exists and is not empty", [ctx.tmp / "out"])


@case("synth", "read-only output directory")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    out = ctx.tmp / "out" / "ds"
    return Expect((*SYNTH, "--out", out), 2, out, r"Permission denied", [ctx.tmp / "out"],
                  read_only=[ctx.tmp / "out"])


@case("synth", "full disk")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    out = ctx.tmp / "out" / "ds"
    return Expect((*SYNTH, "--out", out), 1, ctx.tmp / "out", r"File too large|No space", [ctx.tmp / "out"],
                  fsize=20_000)


# ---- calib -------------------------------------------------------------------------------------------

def calib_case(ctx, fmt: str, corrupt: Callable[[Path], Path], problem: str) -> Expect:
    src = ctx.data.n if fmt == "nuscenes" else ctx.data.k
    root = ctx.copy(src, fmt)
    named = corrupt(root)
    (ctx.tmp / "out").mkdir()
    store = ctx.tmp / "out" / "s.zarr"
    return Expect(("calib", "--dataset", fmt, "--root", root, "--store", store), 2, named, problem,
                  [ctx.tmp / "out"])


CALIB_INPUT = {
    # fault: (format, corrupt(root) -> the file the error names, problem regex)
    "truncated scan (nuScenes)": ("nuscenes", lambda r: truncate(nus_scan(r), 7), "not a multiple of 20"),
    "empty scan (nuScenes)": ("nuscenes", lambda r: empty(nus_scan(r)), r"empty|no points|0 points"),
    "label count mismatch (nuScenes)": ("nuscenes", lambda r: truncate(nus_lidarseg(r, nus_scan(r)), 3),
                                        r"has \d+ labels but .* has \d+ points"),
    "missing image (nuScenes)": ("nuscenes", lambda r: _unlink(first(r, "samples/CAM_BACK/*.jpg")),
                                 "image is missing"),
    "truncated image (nuScenes)": ("nuscenes", lambda r: truncate(first(r, "samples/CAM_BACK/*.jpg"), 2000),
                                   r"truncated JPEG \(no end-of-image marker\)"),
    "corrupt image (nuScenes)": ("nuscenes", lambda r: garbage(first(r, "samples/CAM_BACK/*.jpg")),
                                 "not a JPEG image"),
    "image of another size (nuScenes)": ("nuscenes", lambda r: small_jpeg(first(r, "samples/CAM_BACK/*.jpg")),
                                         "image is 40x30, sample_data says 400x225"),
    "zero focal length (nuScenes calibrated_sensor.json)": ("nuscenes", zero_focal_nuscenes, "focal length"),
    "non-orthonormal rotation (nuScenes calibrated_sensor.json)": ("nuscenes", non_unit_rotation_nuscenes,
                                                                   "not a unit quaternion"),
    "truncated scan (KITTI)": ("semantickitti", lambda r: truncate(first(r, "sequences/00/velodyne/*.bin"), 5),
                               "multiple of 16"),
    "empty scan (KITTI)": ("semantickitti", lambda r: empty(first(r, "sequences/00/velodyne/*.bin")),
                           r"empty|no points|0 points"),
    "label count mismatch (KITTI)": ("semantickitti", lambda r: truncate(first(r, "sequences/00/labels/*.label"), 8),
                                     r"labels? .*points|points .*labels?"),
    "missing image (KITTI)": ("semantickitti", lambda r: _unlink(first(r, "sequences/00/image_2/*.png")),
                              "image missing"),
    "truncated image (KITTI)": ("semantickitti", lambda r: truncate(first(r, "sequences/00/image_2/*.png"), 2000),
                                r"truncated PNG \(no IEND chunk\)"),
    "corrupt image (KITTI)": ("semantickitti", lambda r: garbage(first(r, "sequences/00/image_2/*.png")),
                              "not a PNG image"),
    "zero focal length (KITTI calib.txt P2)": ("semantickitti",
                                               lambda r: kitti_calib(r, "P2", [0.0] + kitti_p2(r)[1:]),
                                               "P2 is not a camera matrix"),
    "non-orthonormal rotation (KITTI calib.txt Tr)": ("semantickitti",
                                                      lambda r: kitti_calib(r, "Tr", [1.1, 0, 0, 0, 0, 1, 0, 0, 0, 0,
                                                                                      1, 0]),
                                                      "not orthonormal"),
}


def small_jpeg(path: Path) -> Path:
    """Replace the image with a valid 40x30 JPEG."""
    import cv2

    cv2.imwrite(str(path), np.full((30, 40, 3), 128, np.uint8))
    return path


def _unlink(path: Path) -> Path:
    path.unlink()
    return path


for _fault, (_fmt, _corrupt, _problem) in CALIB_INPUT.items():
    case("calib", _fault)(lambda ctx, f=_fmt, c=_corrupt, p=_problem: calib_case(ctx, f, c, p))


@case("calib", "non-finite time (KITTI times.txt)")
def _(ctx):
    root = ctx.copy(ctx.data.k, "root")
    times = root / "sequences/00/times.txt"
    times.write_text("nan\n" + "".join(times.read_text().splitlines(keepends=True)[1:]))
    return Expect(("calib", "--dataset", "semantickitti", "--root", root, "--store", ctx.tmp / "s.zarr"), 2, times,
                  r"line 1: time is not finite \('nan'\)", [ctx.tmp])


@case("calib", "calib.txt not UTF-8")
def _(ctx):
    root = ctx.copy(ctx.data.k, "root")
    calib = root / "sequences/00/calib.txt"
    calib.write_bytes(calib.read_bytes() + b"\xff")
    return Expect(("calib", "--dataset", "semantickitti", "--root", root, "--store", ctx.tmp / "s.zarr"), 2, calib,
                  r"not UTF-8 text \(byte 0xff at offset \d+, line \d+\)", [ctx.tmp])


@case("calib", "labeled list not UTF-8")
def _(ctx):
    listing = ctx.tmp / "list.txt"
    listing.write_bytes(b"\xff\n")
    return Expect(("calib", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", ctx.tmp / "s.zarr",
                   "--labeled-list", listing), 2, listing, r"not UTF-8 text \(byte 0xff at offset 0, line 1\)",
                  [ctx.tmp])


@case("calib", "--store is the dataset root (--overwrite)")
def _(ctx):
    root = ctx.copy(ctx.data.n, "root")
    return Expect(("calib", "--dataset", "nuscenes", "--root", root, "--store", root, "--overwrite"), 2, root,
                  "is or holds the dataset root", [ctx.tmp])


@case("calib", "--overwrite of a folder that is not a store")
def _(ctx):
    (ctx.tmp / "mine").mkdir()
    (ctx.tmp / "mine" / "thesis.tex").write_text("mine\n")
    return Expect(("calib", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", ctx.tmp / "mine",
                   "--overwrite"), 2, ctx.tmp / "mine", "exists and is not a segprep store; not replacing it",
                  [ctx.tmp])


@case("calib", "store of another dataset")
def _(ctx):
    store = other_dataset(ctx)
    return Expect(("calib", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", store), 2, store,
                  "store holds dataset 'semantickitti', not 'nuscenes'", [store])


@case("calib", "store of another schema version")
def _(ctx):
    store = other_schema(ctx)
    return Expect(("calib", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", store), 2, store,
                  "schema version 999 is not supported", [store])


@case("calib", "read-only output directory")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    store = ctx.tmp / "out" / "s.zarr"
    return Expect(("calib", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", store), 2, store,
                  "Permission denied", [ctx.tmp / "out"], read_only=[ctx.tmp / "out"])


@case("calib", "a file in the store's path")
def _(ctx):
    blocker = ctx.tmp / "out"
    blocker.write_text("mine\n")
    store = blocker / "s.zarr"
    return Expect(("calib", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", store), 2, store,
                  r"\(File exists: .*out\)", [blocker])


@case("calib", "full disk (new store)")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    store = ctx.tmp / "out" / "s.zarr"
    return Expect(("calib", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", store), 1, store,
                  r"File too large|No space", [ctx.tmp / "out"], fsize=600)


@case("calib", "full disk (--overwrite of a store)")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    store = ctx.tmp / "out" / "s.zarr"
    shutil.copytree(ctx.data.k_store, store)
    return Expect(("calib", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", store, "--overwrite"), 1,
                  store, r"File too large|No space", [ctx.tmp / "out"], fsize=600)


# ---- inspect -----------------------------------------------------------------------------------------

@case("inspect", "no store")
def _(ctx):
    return Expect(("inspect", ctx.tmp / "none.zarr"), 2, ctx.tmp / "none.zarr", "no segprep store here", [ctx.tmp])


@case("inspect", "a dataset root, not a store")
def _(ctx):
    return Expect(("inspect", ctx.data.n), 2, ctx.data.n, "no segprep store here", [ctx.data.n])


@case("inspect", "store of another schema version")
def _(ctx):
    store = other_schema(ctx)
    return Expect(("inspect", store), 2, store, "schema version 999 is not supported", [store])


@case("inspect", "corrupt zarr.json")
def _(ctx):
    store = ctx.copy(ctx.data.n_store)
    garbage(store / "zarr.json")
    return Expect(("inspect", store), 2, store, "cannot open the store", [store])


@case("inspect", "rays parameters no rays command takes (samples edited to 10^9)")
def _(ctx):
    """Training would hold rays x 10^9 samples (killed for memory, before the check)."""
    import zarr

    store = ctx.copy(ctx.data.rays_store)
    rays = zarr.open_group(str(store / "rays"), mode="r+")
    rays.attrs["parameters"] = {**rays.attrs["parameters"], "samples": 10**9}
    return Expect(("inspect", store), 2, store, r"rays/attributes/parameters/samples: 1000000000 is greater than the "
                  "maximum of 10000", [store])


@case("inspect", "corrupt table chunk")
def _(ctx):
    store = ctx.copy(ctx.data.masks_store)
    garbage(store / "masks" / "done" / "c" / "0")
    return Expect(("inspect", store), 2, store / "masks", r"corrupt|cannot read|cannot decode", [store])


@case("inspect", "corrupt chunk of the rays' mask sources")
def _(ctx):
    store = ctx.copy(ctx.data.rays_store)
    garbage(store / "rays" / "masks_source" / "c" / "0")
    return Expect(("inspect", store), 2, store / "rays", r"cannot read the group: corrupt or truncated data", [store])


@case("inspect", "store without its scans group")
def _(ctx):
    store = ctx.copy(ctx.data.n_store)
    shutil.rmtree(store / "scans")
    return Expect(("inspect", store), 2, store, "the store has no 'scans' group", [store])


@case("inspect", "lost table chunk file (an incomplete copy)")
def _(ctx):
    store = ctx.copy(ctx.data.n_store)
    (store / "scans" / "num_points" / "c" / "0").unlink()
    return Expect(("inspect", store), 2, store / "scans" / "num_points" / "c" / "0",
                  r"missing \(1 data file of group scans is absent: copied incompletely\?", [store])


@case("rays", "lost masks shard file (an incomplete copy)")
def _(ctx):
    store = ctx.copy(ctx.data.masks_store)
    lost = store / "masks" / "segments" / "c" / "1" / "0" / "0"
    lost.unlink()
    return Expect(rays_args(store, ctx.data.n), 2, lost, r"missing \(1 data file of group masks is absent", [store])


@case("rays", "corrupt masks chunk in the store")
def _(ctx):
    store = ctx.copy(ctx.data.masks_store)
    garbage(store / "masks" / "segments" / "c" / "0" / "0" / "0")  # shard 0: the segment maps of views 0 and 1
    return Expect(rays_args(store, ctx.data.n), 2, store / "masks" / "segments",
                  r"cannot read the masks of view 0 \(corrupt chunk", [store / "masks"])


@case("train", "rays group of other views (copied from another store)")
def _(ctx):
    import zarr

    store = ctx.copy(ctx.data.rays_store)
    zarr.open_group(str(store / "rays"), mode="r+").attrs["views_fingerprint"] = "0" * 64
    args = (*train_args(store, ctx.data.n, ctx.tmp / "out" / "run"), "--mode", "no-sam", "--labeled-fraction", 0.5)
    return Expect(args, 2, store / "rays", r"was computed for other views than the store's \(another dataset, split "
                  r"or calibration\); recompute it with `segprep rays --overwrite`", [store])


@case("masks", "group without its zarr.json (--resume)")
def _(ctx):
    store = ctx.copy(ctx.data.masks_store)
    (store / "masks" / "zarr.json").unlink()
    return Expect(masks_args(store, ctx.data.n, "--resume"), 2, store / "masks",
                  r"is incomplete \(its zarr.json is missing\); recompute it with `segprep masks --overwrite`", [store])


# ---- export-sam --------------------------------------------------------------------------------------

EXPORT = ("export-sam", "--tiny", "--variant", "sam", "--seed", 0)


@case("export-sam", "corrupt checkpoint")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    ckpt = garbage(ctx.tmp / "sam_vit_b.pth")
    return Expect(("export-sam", "--checkpoint", ckpt, "--model-type", "vit_b", "--variant", "sam", "--out",
                   ctx.tmp / "out" / "m"), 2, ckpt, "not a PyTorch state dict", [ctx.tmp / "out"])


@case("export-sam", "read-only output directory")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    out = ctx.tmp / "out" / "m"
    return Expect((*EXPORT, "--out", out), 2, out, "Permission denied", [ctx.tmp / "out"],
                  read_only=[ctx.tmp / "out"])


@case("export-sam", "a file in the output's path")
def _(ctx):
    blocker = ctx.tmp / "out"
    blocker.write_text("mine\n")
    out = blocker / "m"
    return Expect((*EXPORT, "--out", out), 2, out, r"\(File exists: .*out\)", [blocker])


@case("export-sam", "full disk")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    out = ctx.tmp / "out" / "m"
    return Expect((*EXPORT, "--out", out), 1, ctx.tmp / "out", r"File too large|No space", [ctx.tmp / "out"],
                  fsize=64_000)


# ---- masks -------------------------------------------------------------------------------------------

def resume_group(ctx: Ctx, group: str, store: Path, root: Path, before: Callable[[], None] | None = None):
    """After the fault: (fix it), --resume, and the masks / rays group is the uninterrupted run's bytes."""
    args = {"masks": masks_args, "rays": rays_args}[group]

    def check():
        if before is not None:
            before()
        ok(segprep(*args(store, root, "--resume")))
        assert digest(store, group) == ctx.data.refs[group]
        assert not leftovers(store)
    return check


def image_fault(ctx, how: Callable[[Path], Path], problem: str) -> Expect:
    """View 5's image is damaged: shards 0-1 (views 0-3) are written, shard 2 is refused."""
    root = ctx.copy(ctx.data.n, "root")
    store = ctx.copy(ctx.data.n_store)
    image = view_image(store, root, 5)
    good = image.read_bytes()
    how(image)
    return Expect(masks_args(store, root), 2, image, problem, [store], state="resumable",
                  after=resume_group(ctx, "masks", store, root, lambda: image.write_bytes(good)))


@case("masks", "missing image")
def _(ctx):
    root = ctx.copy(ctx.data.n, "root")
    store = ctx.copy(ctx.data.n_store)
    image = _unlink(view_image(store, root, 5))
    return Expect(masks_args(store, root), 2, image, "image not found", [store])  # found before anything is written


@case("masks", "corrupt image")
def _(ctx):
    return image_fault(ctx, garbage, r"cannot decode the image \(corrupt, or not an image\)")


@case("masks", "truncated image")
def _(ctx):
    return image_fault(ctx, lambda p: truncate(p, len(p.read_bytes()) // 2), r"truncated JPEG")


@case("masks", "store of another dataset")
def _(ctx):
    store = other_dataset(ctx)
    return Expect(masks_args(store, ctx.data.n), 2, store, "store holds dataset 'semantickitti', not 'nuscenes'",
                  [store])


@case("masks", "store of another schema version")
def _(ctx):
    store = other_schema(ctx)
    return Expect(masks_args(store, ctx.data.n), 2, store, "schema version 999 is not supported", [store])


@case("masks", "no store")
def _(ctx):
    return Expect(masks_args(ctx.tmp / "none.zarr", ctx.data.n), 2, ctx.tmp / "none.zarr", "no segprep store here",
                  [ctx.tmp])


@case("masks", "read-only store")
def _(ctx):
    store = ctx.copy(ctx.data.n_store)
    return Expect(masks_args(store, ctx.data.n), 2, store, "Permission denied", [store], read_only=[store])


@case("masks", "read-only store, resumed group")
def _(ctx):
    store = ctx.copy(ctx.data.masks_store)
    import zarr

    zarr.open_group(str(store / "masks"), mode="r+")["done"][4:6] = False  # one shard still to do
    return Expect(masks_args(store, ctx.data.n, "--resume"), 2, store, "Permission denied", [store],
                  read_only=[store])


@case("masks", "full disk")
def _(ctx):
    store = ctx.copy(ctx.data.n_store)
    return Expect(masks_args(store, ctx.data.n), 1, store / "masks", r"File too large|No space", [store],
                  state="resumable", fsize=8_000, after=resume_group(ctx, "masks", store, ctx.data.n))


@case("masks", "corrupt chunk in the store (--resume)")
def _(ctx):
    store = ctx.copy(ctx.data.masks_store)
    garbage(store / "masks" / "done" / "c" / "0")
    return Expect(masks_args(store, ctx.data.n, "--resume"), 2, store / "masks" / "done", r"corrupt", [store])


@case("rays", "corrupt chunk in the store (--resume)")
def _(ctx):
    store = ctx.copy(ctx.data.rays_store)
    garbage(store / "rays" / "done" / "c" / "0")
    return Expect(rays_args(store, ctx.data.n, "--resume"), 2, store / "rays" / "done", r"corrupt", [store])


XFAIL: dict[str, str] = {}


@case("masks", "SAM model directory without model.json")
def _(ctx):
    store = ctx.copy(ctx.data.n_store)
    (ctx.tmp / "model").mkdir()
    return Expect(("masks", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", store, "--model",
                   ctx.tmp / "model"), 2, ctx.tmp / "model" / "model.json", "missing", [store])


@case("masks", "SAM model.json corrupt")
def _(ctx):
    store = ctx.copy(ctx.data.n_store)
    (ctx.tmp / "model").mkdir()
    garbage(ctx.tmp / "model" / "model.json")
    return Expect(("masks", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", store, "--model",
                   ctx.tmp / "model"), 2, ctx.tmp / "model" / "model.json", r"JSON|corrupt|not", [store])


# ---- rays --------------------------------------------------------------------------------------------

def rays_scan_fault(ctx, how: Callable[[Path], Path], problem: str) -> Expect:
    """Scan 1 (views 6-11) is damaged after calib: shards 0-2 (scan 0) are written, shard 3 is refused."""
    root = ctx.copy(ctx.data.n, "root")
    store = ctx.copy(ctx.data.n_store)
    scan = nus_scan(root, 1)
    good = scan.read_bytes()
    how(scan)
    return Expect(rays_args(store, root), 2, scan, problem, [store], state="resumable",
                  after=resume_group(ctx, "rays", store, root, lambda: scan.write_bytes(good)))


@case("rays", "truncated scan")
def _(ctx):
    return rays_scan_fault(ctx, lambda p: truncate(p, 7), "not a multiple of 20")


@case("rays", "scan with other points than at calib")
def _(ctx):  # rays reads no label file: the point count disagrees with the store's
    return rays_scan_fault(ctx, lambda p: truncate(p, 20 * 100),
                           r"scan has \d+ points, the store's scans table says \d+ \(files changed since calib\?\)")


@case("rays", "empty scan")
def _(ctx):
    return rays_scan_fault(ctx, empty, r"empty|no points|0 points")


@case("rays", "store of another dataset")
def _(ctx):
    store = other_dataset(ctx)
    return Expect(rays_args(store, ctx.data.n), 2, store, "store holds dataset 'semantickitti', not 'nuscenes'",
                  [store])


@case("rays", "store of another schema version")
def _(ctx):
    store = other_schema(ctx)
    return Expect(rays_args(store, ctx.data.n), 2, store, "schema version 999 is not supported", [store])


@case("rays", "store edited after calib (zero focal length)")
def _(ctx):
    store = edited_after_calib(ctx, "K")
    return Expect(rays_args(store, ctx.data.n), 2, store / "views", r"view 3 \(CAM_\w+ of scan .*\): K is not a "
                  "pinhole camera's", [store])


@case("rays", "read-only store")
def _(ctx):
    store = ctx.copy(ctx.data.n_store)
    return Expect(rays_args(store, ctx.data.n), 2, store, "Permission denied", [store], read_only=[store])


@case("rays", "full disk")
def _(ctx):
    store = ctx.copy(ctx.data.n_store)
    return Expect(rays_args(store, ctx.data.n), 1, store / "rays", r"File too large|No space", [store],
                  state="resumable", fsize=4_000, after=resume_group(ctx, "rays", store, ctx.data.n))


# ---- parallax ----------------------------------------------------------------------------------------

def parallax_args(store, root):
    return ("parallax", "--dataset", "nuscenes", "--root", root, "--store", store, "--summary-only")


@case("parallax", "a view of another scan (views/scan_index edited)")
def _(ctx):
    """It would measure the view with the other scan's points, exit 0."""
    import zarr

    store = ctx.copy(ctx.data.n_store, "edited.zarr")
    index = zarr.open_group(str(store / "views"), mode="r+")["scan_index"]
    rows = index[...]
    rows[0] = 1 - rows[0]
    index[...] = rows
    return Expect(parallax_args(store, ctx.data.n), 2, store / "views",
                  r"view 0: views/scan does not match scans row 1 \(\w+\), the row views/scan_index gives it", [store])


@case("parallax", "truncated scan")
def _(ctx):
    root = ctx.copy(ctx.data.n, "root")
    scan = truncate(nus_scan(root, 1), 7)
    return Expect(parallax_args(ctx.data.n_store, root), 2, scan, "not a multiple of 20", [ctx.data.n_store])


@case("parallax", "store of another dataset")
def _(ctx):
    store = other_dataset(ctx)
    return Expect(parallax_args(store, ctx.data.n), 2, store, "store holds dataset 'semantickitti', not 'nuscenes'",
                  [store])


@case("parallax", "store of another schema version")
def _(ctx):
    store = other_schema(ctx)
    return Expect(parallax_args(store, ctx.data.n), 2, store, "schema version 999 is not supported", [store])


@case("parallax", "store edited after calib (scaled rotation)")
def _(ctx):
    store = edited_after_calib(ctx, "T_lidar_cam_lidar_time")
    return Expect(parallax_args(store, ctx.data.n), 2, store / "views",
                  r"view 3 .*: T_lidar_cam_lidar_time is not a rigid transform", [store])


# ---- figures --------------------------------------------------------------------------------------------

def viz_masks_args(ctx, out):
    return ("viz", "masks", "--dataset", "nuscenes", "--root", ctx.data.n, "--store", ctx.data.masks_store,
            "--view", 0, "--out", out)


@case("viz masks", "a file in the output's path")
def _(ctx):
    blocker = ctx.tmp / "out"
    blocker.write_text("mine\n")
    out = blocker / "v.png"
    return Expect(viz_masks_args(ctx, out), 2, out, r"cannot write the figure \(File exists: .*out\)", [blocker])


@case("viz masks", "read-only output directory")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    out = ctx.tmp / "out" / "v.png"
    return Expect(viz_masks_args(ctx, out), 2, out, "Permission denied", [ctx.tmp / "out"],
                  read_only=[ctx.tmp / "out"])


@case("viz masks", "full disk")
def _(ctx):
    """No partial figure and no temporary file are left."""
    (ctx.tmp / "out").mkdir()
    out = ctx.tmp / "out" / "v.png"
    return Expect(viz_masks_args(ctx, out), 1, out, r"File too large|No space", [ctx.tmp / "out"], fsize=2_000)


# ---- train / eval / predict ----------------------------------------------------------------------------

def train_args(store, root, out):
    return ("train", "--dataset", "nuscenes", "--root", root, "--store", store, "--out", out, *TRAIN)


@case("train", "bad setting in --config (grad_clip 0: nothing would be learned)")
def _(ctx):
    conf = ctx.tmp / "c.json"
    conf.write_text('{"grad_clip": 0}\n')
    run = ctx.tmp / "out" / "run"
    (ctx.tmp / "out").mkdir()
    return Expect((*train_args(ctx.data.n_store, ctx.data.n, run), "--config", conf), 2, conf,
                  r"grad_clip must be positive, got 0", [ctx.tmp])


@case("train", "--config not UTF-8")
def _(ctx):
    conf = ctx.tmp / "c.json"
    conf.write_bytes(b'{"epochs": 2}\xff')
    (ctx.tmp / "out").mkdir()
    return Expect((*train_args(ctx.data.n_store, ctx.data.n, ctx.tmp / "out" / "run"), "--config", conf), 2, conf,
                  r"not UTF-8 text \(byte 0xff at offset 13, line 1\)", [ctx.tmp])


@case("train", "store of another dataset")
def _(ctx):
    store = other_dataset(ctx)
    return Expect(train_args(store, ctx.data.n, ctx.tmp / "out" / "run"), 2, store,
                  "store holds dataset 'semantickitti', not 'nuscenes'", [store, ctx.tmp / "out"])


@case("train", "store edited after calib (scaled rotation)")
def _(ctx):
    store = edited_after_calib(ctx, "T_lidar_cam")
    return Expect(train_args(store, ctx.data.n, ctx.tmp / "out" / "run"), 2, store / "views", r"view 3 .*: T_lidar_cam is not a rigid transform",
                  [store, ctx.tmp / "out"])


@case("train", "label count mismatch")
def _(ctx):
    root = ctx.copy(ctx.data.n, "root")
    labels = truncate(nus_lidarseg(root, nus_scan(root, 0)), 3)
    return Expect(train_args(ctx.data.n_store, root, ctx.tmp / "out" / "run"), 2, labels,
                  r"has \d+ labels but .* has \d+ points", [ctx.tmp / "out"])


@case("train", "corrupt rays chunk in the store")
def _(ctx):
    store = ctx.copy(ctx.data.rays_store)
    garbage(store / "rays" / "direction" / "c" / "0" / "0" / "0")
    args = (*train_args(store, ctx.data.n, ctx.tmp / "out" / "run"), "--mode", "no-sam", "--labeled-fraction", 0.5)
    return Expect(args, 2, store / "rays", "corrupt chunk", [store])


@case("train", "corrupt rays chunk, read in a DataLoader worker")
def _(ctx):
    """torch re-raises a worker's exception as its type called with the traceback text: the file and the
    problem must still arrive as the one line, and the workers must not keep the command alive."""
    store = ctx.copy(ctx.data.rays_store)
    garbage(store / "rays" / "direction" / "c" / "0" / "0" / "0")
    args = (*train_args(store, ctx.data.n, ctx.tmp / "out" / "run"), "--mode", "no-sam", "--labeled-fraction", 0.5,
            "--workers", 2)
    return Expect(args, 2, store / "rays", "corrupt chunk", [store])


@case("train", "learning rate so high that training diverges (`--lr 1e30`)")
def _(ctx):
    """The loss of step 2 is NaN: the run stops before saving anything of it (here: before any checkpoint)."""
    run = ctx.tmp / "out" / "run"
    args = (*train_args(ctx.data.n_store, ctx.data.n, run), "--max-steps", 3, "--epochs", 3, "--lr", "1e30")

    def nothing_saved():
        assert not (run / "checkpoint.pt").exists() and not (run / "model.pt").exists()
        logged = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        assert [m["step"] for m in logged] == [1, 2] and logged[-1]["loss"] is None  # NaN: null in strict JSON

    return Expect(args, 1, run, r"the loss is not finite at step 2 \(nan\): stopped without saving it \(no checkpoint "
                                r"was written yet; metrics.jsonl shows the terms\)", [run], "nothing saved",
                  after=nothing_saved)


@case("train", "output holds a run")
def _(ctx):
    run = ctx.copy(ctx.data.run)
    return Expect(train_args(ctx.data.n_store, ctx.data.n, run), 2, run, "already holds a run", [run])


@case("train", "read-only output directory")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    return Expect(train_args(ctx.data.n_store, ctx.data.n, ctx.tmp / "out" / "run"), 2, ctx.tmp / "out" / "run",
                  "Permission denied", [ctx.tmp / "out"], read_only=[ctx.tmp / "out"])


@case("train", "output path is a file")
def _(ctx):
    out = ctx.tmp / "run"
    out.write_text("mine\n")
    return Expect(train_args(ctx.data.n_store, ctx.data.n, out), 2, out, r"File exists", [out])


@case("train", "full disk")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    run = ctx.tmp / "out" / "run"

    def rerun():  # with space again, --resume (from the start: no checkpoint was written) gives the same model
        assert not (run / "checkpoint.pt").exists() and not leftovers(run)
        ok(segprep(*train_args(ctx.data.n_store, ctx.data.n, run), "--resume"))
        assert (run / "model.pt").read_bytes() == (ctx.data.run / "model.pt").read_bytes()
        assert not leftovers(run)
    return Expect(train_args(ctx.data.n_store, ctx.data.n, run), 1, run, r"File too large|No space",
                  [ctx.tmp / "out"], state="resumable", fsize=1_000_000, after=rerun)


def eval_args(run, root):
    return ("eval", "--run", run, "--dataset", "nuscenes", "--root", root, "--split", "train")


def predict_args(run, root, out):
    return ("predict", "--run", run, "--dataset", "nuscenes", "--root", root, "--split", "train", "--out", out)


@case("eval", "run without a model")
def _(ctx):
    (ctx.tmp / "run").mkdir()
    return Expect(eval_args(ctx.tmp / "run", ctx.data.n), 2, ctx.tmp / "run", "no inference model", [ctx.tmp / "run"])


@case("eval", "corrupt model.pt")
def _(ctx):
    run = ctx.copy(ctx.data.run)
    garbage(run / "model.pt")
    return Expect(eval_args(run, ctx.data.n), 2, run / "model.pt", r"cannot read|not a|corrupt", [run])


@case("eval", "label count mismatch")
def _(ctx):
    root = ctx.copy(ctx.data.n, "root")
    labels = truncate(nus_lidarseg(root, nus_scan(root, 1)), 3)
    run = ctx.copy(ctx.data.run)
    return Expect(eval_args(run, root), 2, labels, r"has \d+ labels but .* has \d+ points", [run])


@case("eval", "label count mismatch, with reading threads")
def _(ctx):
    root = ctx.copy(ctx.data.n, "root")
    labels = truncate(nus_lidarseg(root, nus_scan(root, 1)), 3)
    run = ctx.copy(ctx.data.run)
    return Expect((*eval_args(run, root), "--workers", 2), 2, labels, r"has \d+ labels but .* has \d+ points", [run])


@case("eval", "read-only run directory")
def _(ctx):
    run = ctx.copy(ctx.data.run)
    return Expect(eval_args(run, ctx.data.n), 2, run, "Permission denied", [run], read_only=[run])


@case("eval", "full disk")
def _(ctx):
    run = ctx.copy(ctx.data.run)
    return Expect(eval_args(run, ctx.data.n), 1, run, r"File too large|No space", [run], fsize=1_000)


@case("eval", "--run names the run's checkpoint.pt")
def _(ctx):
    run = ctx.copy(ctx.data.run)
    return Expect(eval_args(run / "checkpoint.pt", ctx.data.n), 2, run / "checkpoint.pt",
                  "is not an inference model: pass the run directory or its model.pt", [run])


@case("predict", "--out is the dataset root (its labels)")
def _(ctx):
    root = ctx.copy(ctx.data.n, "root")
    return Expect(predict_args(ctx.data.run, root, root), 2, root, "is the dataset root, whose lidarseg/ files are "
                  "the ground truth", [root])


@case("predict", "truncated scan")
def _(ctx):
    root = ctx.copy(ctx.data.n, "root")
    scan = truncate(nus_scan(root, 0), 7)
    return Expect(predict_args(ctx.data.run, root, ctx.tmp / "out" / "p"), 2, scan, "not a multiple of 20",
                  [ctx.tmp / "out"])


@case("predict", "read-only output directory")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    return Expect(predict_args(ctx.data.run, ctx.data.n, ctx.tmp / "out" / "p"), 2, ctx.tmp / "out" / "p",
                  "Permission denied", [ctx.tmp / "out"], read_only=[ctx.tmp / "out"])


@case("predict", "output path is a file")
def _(ctx):
    out = ctx.tmp / "pred"
    out.write_text("mine\n")
    return Expect(predict_args(ctx.data.run, ctx.data.n, out), 2, out, r"File exists", [out])


@case("predict", "full disk")
def _(ctx):
    (ctx.tmp / "out").mkdir()
    out = ctx.tmp / "out" / "p"
    def rerun():  # with space again, the same command completes; nothing half-written was left
        ok(segprep(*predict_args(ctx.data.run, ctx.data.n, out)))
        assert len(list(out.rglob("*_lidarseg.bin"))) == 2
    return Expect(predict_args(ctx.data.run, ctx.data.n, out), 1, out, r"File too large|No space", [ctx.tmp / "out"],
                  state="resumable", fsize=16_000, after=rerun)


# ---- the test --------------------------------------------------------------------------------------------

REPORT: list[dict] = []


@pytest.fixture(scope="module", autouse=True)
def report():
    yield
    path = os.environ.get("SEGPREP_ROBUSTNESS_REPORT")
    if path and REPORT:
        with open(path, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            f.writelines(json.dumps(row) + "\n" for row in REPORT)


def record(command: str, fault: str, r, state: str, *dirs: Path) -> None:
    line = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""
    for d in dirs:  # shorter, machine-independent paths in the report
        line = line.replace(f"{d}/", "")
    REPORT.append({"command": command, "fault": fault, "code": r.returncode, "line": line, "state": state})


@pytest.mark.parametrize("key", [pytest.param(k, marks=pytest.mark.xfail(reason=XFAIL[k], strict=True)) if k in XFAIL
                                 else k for k in CASES])
def test_matrix(key, data, tmp_path):
    exp = CASES[key](Ctx(data, tmp_path))
    if exp.read_only:
        works, reason = read_only_works(tmp_path)
        if not works:
            pytest.skip(reason)
    before = snapshot(*exp.watch)
    with chmod_read_only(*exp.read_only) if exp.read_only else _nothing():
        r = segprep(*exp.args, fsize=exp.fsize, read_only=bool(exp.read_only))
    command, fault = key.split(" | ")
    record(command, fault, r, exp.state, tmp_path, data.base)
    line = one_line(r, exp.code)
    assert str(exp.file) in line, f"the error does not name {exp.file}: {line}"
    assert re.search(exp.problem, line), line
    if exp.state == "unchanged":
        assert snapshot(*exp.watch) == before, "the store / output changed"
    else:
        assert not leftovers(*exp.watch), leftovers(*exp.watch)
    if exp.after is not None:
        exp.after()


@contextmanager
def _nothing():
    yield


# ---- interruption and concurrency ------------------------------------------------------------------------

def _kill_at_random_point(args, store: Path, group: str, seed: int, signum=signal.SIGKILL):
    """Start `args`, send `signum` (SIGKILL) at a seeded random point (after a random number of finished
    shards, a random time into the next one, which may fall in its computation or in its writes); returns
    (the views done when it ended, its CompletedProcess)."""
    import zarr

    rng = np.random.default_rng(seed)
    after_shards = int(rng.integers(0, VIEWS // PER_SHARD))
    delay = float(rng.uniform(0.0, 0.3))
    p = segprep(*args, wait=False)
    flag = store / group / ("zarr.json" if after_shards == 0 else f"done/c/{after_shards - 1}")
    t0 = time.monotonic()
    while not flag.exists() and p.poll() is None:
        assert time.monotonic() - t0 < 120, "timed out"
        time.sleep(0.005)
    time.sleep(delay)
    p.send_signal(signum)
    r = finish(p)
    if not (store / group / "done").exists():
        return 0, r
    return int(zarr.open_group(str(store / group), mode="r")["done"][...].sum()), r


@pytest.mark.parametrize("command", ["masks", "rays"])
@pytest.mark.parametrize("seed", [0, 1])
def test_sigkill_at_a_random_point_then_resume_is_byte_identical(command, seed, data, tmp_path):
    store = Ctx(data, tmp_path).copy(data.n_store)
    make = masks_args if command == "masks" else rays_args
    done, _ = _kill_at_random_point(make(store, data.n), store, command, seed=100 * seed + len(command))
    r = ok(segprep(*make(store, data.n, "--resume")))
    views = "images" if command == "masks" else "views"
    assert f"{VIEWS - done} {views} processed, {done} skipped" in r.stdout, r.stdout
    assert digest(store, command) == data.refs[command]
    assert not leftovers(store)
    REPORT.append({"command": command, "fault": f"SIGKILL at a random point (seed {seed}), then --resume",
                   "code": -9, "line": f"killed with {done}/{VIEWS} views done", "state": "resumed: byte-identical"})


@pytest.mark.parametrize("command", ["masks", "rays"])
def test_sigterm_at_a_random_point_is_one_line_then_resume_is_byte_identical(command, data, tmp_path):
    """A scheduler's SIGTERM (preemption, scancel, time limit) ends masks and rays as Ctrl-C does: the shard
    being written is finished, the finished views of the one being computed kept, one line, exit 143; --resume
    gives the uninterrupted store."""
    store = Ctx(data, tmp_path).copy(data.n_store)
    make = masks_args if command == "masks" else rays_args
    done, r = _kill_at_random_point(make(store, data.n), store, command, seed=7 + len(command),
                                    signum=signal.SIGTERM)
    if r.returncode != 0:  # (0: it had finished before the signal came)
        assert one_line(r, 143) == ("error: stopped by SIGTERM; what is finished is kept: rerun with --resume to "
                                    "continue")
    r = ok(segprep(*make(store, data.n, "--resume")))
    assert digest(store, command) == data.refs[command] and not leftovers(store)
    REPORT.append({"command": command, "fault": "SIGTERM at a random point, then --resume", "code": 143,
                   "line": "error: stopped by SIGTERM; what is finished is kept: rerun with --resume to continue",
                   "state": f"resumed: byte-identical ({done}/{VIEWS} views done at the stop)"})


HOLD = """
import sys
from pathlib import Path
from segprep.file_lock import FileLock
from segprep.store.sharded import _lock_dir
lock = FileLock(_lock_dir(Path(sys.argv[1])) / sys.argv[2])
assert lock.acquire(exclusive=True, blocking=False)
print("held", flush=True)
sys.stdin.readline()
"""


@pytest.mark.parametrize("command", ["masks", "rays"])
def test_a_shard_another_writer_holds_is_left_to_it(command, data, tmp_path):
    """Another writer holds shard 0 (a stand-in process holding its lock exactly as a writer does): this run
    leaves that shard to it with one warning line naming the holder, writes its other shards and exits 0; the
    store then resumes to the bytes of an uninterrupted run."""
    store = Ctx(data, tmp_path).copy(data.n_store)
    make = masks_args if command == "masks" else rays_args
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(store), f"{command}.shard-000000.lock"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        r = ok(segprep(*make(store, data.n)))
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(  # (the holder still holds it at the end: no more)
            f"warning: {store / command}: shard 0 (views 0-1) is being written by pid {holder.pid}"), r.stderr
        assert "(1 left to another process writing them)" in r.stdout
        import zarr

        done = zarr.open_group(str(store / command), mode="r")["done"][...]
        assert not done[:2].any() and done[2:].all()
    finally:
        holder.communicate("\n", timeout=30)
    REPORT.append({"command": command, "fault": "a second writer of the same shard", "code": r.returncode,
                   "line": lines[0].replace(f"{tmp_path}/", ""),
                   "state": "its other shards written; --resume: byte-identical"})
    ok(segprep(*make(store, data.n, "--resume")))
    assert digest(store, command) == data.refs[command] and not leftovers(store)


@pytest.mark.parametrize("command", ["masks", "rays"])
def test_two_writers_started_together_on_one_shard_do_not_corrupt_it(command, data, tmp_path):
    store = Ctx(data, tmp_path).copy(data.n_store)
    make = masks_args if command == "masks" else rays_args
    procs = [segprep(*make(store, data.n, "--resume"), wait=False) for _ in range(2)]
    results = [finish(p) for p in procs]
    assert [r.returncode for r in results] == [0, 0], [r.stderr for r in results]
    for r in results:  # nothing but a shard left to the other
        assert all("is being written by pid" in ln for ln in r.stderr.strip().splitlines()), r.stderr
    ok(segprep(*make(store, data.n, "--resume")))
    assert digest(store, command) == data.refs[command] and not leftovers(store)
    codes = sorted(r.returncode for r in results)
    REPORT.append({"command": command, "fault": "two writers started together on the same shard (--resume)",
                   "code": codes[-1], "line": f"exit codes {codes} (each shard one writes is left to it)",
                   "state": "--resume: byte-identical"})


# ---- reading a read-only store works ---------------------------------------------------------------------

@pytest.mark.parametrize("command", ["inspect", "parallax"])
def test_read_only_store_can_be_read(command, data, tmp_path):
    works, reason = read_only_works(tmp_path)
    if not works:
        pytest.skip(reason)
    store = Ctx(data, tmp_path).copy(data.masks_store)
    args = ("inspect", store) if command == "inspect" else parallax_args(store, data.n)
    before = snapshot(store)
    with chmod_read_only(store):
        r = segprep(*args, read_only=True)
    ok(r)
    assert snapshot(store) == before
    REPORT.append({"command": command, "fault": "read-only store", "code": 0, "line": "(works: reads only)",
                   "state": "unchanged"})
