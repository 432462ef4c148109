"""The command-line contract: --help everywhere, --version, exit codes, one-line errors."""

import subprocess
import sys

import pytest

import segprep

COMMANDS = ["synth", "calib", "inspect", "export-sam", "masks", "rays", "parallax", "train", "eval", "predict", "demo",
            "viz", "viz all"]


def run(*args):
    return subprocess.run([sys.executable, "-m", "segprep", *args], capture_output=True, text=True)


def test_version():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"segprep {segprep.__version__}"


@pytest.mark.parametrize("command", COMMANDS)
def test_help(command):
    r = run(*command.split(), "--help")
    assert r.returncode == 0 and "Usage" in r.stdout


def test_usage_error_is_exit_2():
    r = run("calib", "--dataset", "nuscenes")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_unknown_format_is_exit_2():
    r = run("synth", "--format", "waymo", "--out", "/tmp/x")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_missing_store_is_one_line_exit_2(tmp_path):
    r = run("inspect", str(tmp_path / "nope.zarr"))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"error: {tmp_path / 'nope.zarr'}: no segprep store here (run `segprep calib` first)"]


def test_library_never_imports_the_cli():
    code = ("import sys, segprep, segprep.store, segprep.store.calib, segprep.datasets.subsets, segprep.synth; "
            "print(any(m.startswith('segprep.cli') for m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.strip() == "False", r.stderr
