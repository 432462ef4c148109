"""Test data built once per test run and shared by the test modules and the xdist workers that use it, and the
digest the modules compare stores by."""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
from collections.abc import Callable
from pathlib import Path


def built_once(tmp_path_factory, name: str, build: Callable[[Path], None]) -> Path:
    """The directory `name` in the directory all xdist workers of this test run share, made by `build(dir)`
    once: the first worker to ask builds it under a file lock, a worker asking meanwhile waits for it, later
    ones reuse it. A build that failed (no marker) is redone from an empty directory."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    d, done = base / name, base / f"{name}.done"
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir()
            build(d)
            done.write_text("ok\n")
    return d


def tree_digest(path: Path) -> str:
    """sha256 of every file (relative path and bytes) under `path`, the writers' lock directory .segprep left out."""
    h = hashlib.sha256()
    for f in sorted(p for p in Path(path).rglob("*") if p.is_file() and ".segprep" not in p.relative_to(path).parts):
        h.update(str(f.relative_to(path)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()
