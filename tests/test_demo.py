"""`segprep demo` end to end through the CLI, with settings even smaller than the default (1 sequence x 2
scans, 1x1 SAM prompts, 2 training steps): every step reported, every output there (store groups complete,
eval JSON with a mIoU, figures), a finished demo refused without --overwrite, an interrupted one continued,
and --format semantickitti."""

from __future__ import annotations

import json
import os

import cli_process
import pytest

from segprep.demo import STEPS, DemoSettings

pytestmark = pytest.mark.xdist_group("tiny-sam")  # the run's tiny HQ-SAM (conftest.tiny_sam) is exported on this worker

TINY = ["--set", "sequences=1", "--set", "scans=2", "--set", "sam_points_per_side=1", "--set", "nerf_steps=2",
        "--set", "sup_steps=2", "--set", "max_points=3000", "--set", "rays_per_view=64"]


def demo(*args, timeout=300):
    return cli_process.run(["demo", *args], env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=timeout)


def check_outputs(out, fmt: str, r) -> dict:
    assert r.returncode == 0, r.stdout + r.stderr
    for k, (name, _, _) in enumerate(STEPS, 1):
        assert f"[{k:>2}/{len(STEPS)}] {name}" in r.stdout, name
    assert "summary" in r.stdout and "mIoU" in r.stdout
    record = json.loads((out / "demo.json").read_text())
    assert record["finished"] and set(record["steps"]) == {name for name, _, _ in STEPS}
    assert record["settings"]["format"] == fmt

    from segprep.store import open_store
    from segprep.store.summary import store_summary

    for store, groups in ((out / "store.zarr", {"views", "scans", "masks", "rays"}),
                          (out / "sam.zarr", {"views", "scans", "masks"})):
        top = open_store(store, dataset=fmt)
        assert {n for n, _ in top.groups()} == groups
        for name in groups - {"views", "scans"}:
            assert bool(top[name]["done"][...].all()), (store, name)
        assert store_summary(top)
    top = open_store(out / "store.zarr")
    assert top["masks"].attrs["generator"] == "slic"
    assert open_store(out / "sam.zarr")["masks"].attrs["generator"] == "sam"
    for mode in ("nerf", "sup-only"):
        run = out / "runs" / mode
        assert (run / "model.pt").is_file()
        ev = json.loads((run / "eval_train.json").read_text())  # 1 sequence: no val scans, evaluated on train
        assert ev["miou"] is not None and 0.0 <= ev["miou"] <= 100.0
        assert record["summary"]["runs"][mode]["miou"] == ev["miou"]
    figures = record["summary"]["figures"]
    assert figures and all(os.path.getsize(f) > 0 for f in figures)
    assert (out / "figures" / "sam_masks_view0.png").is_file()
    return record


def test_nuscenes_demo_and_reruns(tmp_path, tiny_sam):
    """One test (not a shared fixture), so that under `pytest -n 2` the demo runs once. The run's tiny HQ-SAM
    stands in for the demo's own export (export-sam is tested in test_sam_export.py; CI's set-up command runs the
    demo with it)."""
    from segprep.demo import run_demo
    from segprep.errors import InputError

    out = tmp_path / "nu"
    tiny = [*TINY, "--sam-model", tiny_sam("hq")]
    r = demo("--out", out, *tiny)
    check_outputs(out, "nuscenes", r)
    assert "training uses the SLIC masks" in r.stdout

    # a finished demo is refused without --overwrite, through the CLI (exit 2, one line) ...
    again = demo("--out", out, *tiny)
    assert again.returncode == 2 and "already holds a finished demo" in again.stderr
    assert "Traceback" not in again.stderr
    with pytest.raises(InputError, match="finished demo"):  # ... also with other settings
        run_demo(out, DemoSettings(sequences=1, scans=3))

    # an interrupted demo continues: as if killed during train-sup-only
    record = json.loads((out / "demo.json").read_text())
    for name in ("train-sup-only", "eval-nerf", "eval-sup-only", "figures"):
        del record["steps"][name]
    record["finished"] = False
    (out / "demo.json").write_text(json.dumps(record))
    with pytest.raises(InputError, match="other settings"):
        run_demo(out, DemoSettings(sequences=1, scans=3))
    again = demo("--out", out, *tiny)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "[ 6/11] rays            done before" in again.stdout
    assert "[ 8/11] train-sup-only  done in" in again.stdout
    check_outputs(out, "nuscenes", again)


def test_not_a_demo_directory_is_refused(tmp_path):
    from segprep.demo import run_demo
    from segprep.errors import InputError

    (tmp_path / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match="is not empty and holds no demo"):  # not a hint to use --overwrite
        run_demo(tmp_path, DemoSettings())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]
    # --overwrite replaces a demo's outputs only: folders that happen to carry its names are somebody's
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "thesis.tex").write_text("mine")
    (tmp_path / "runs").mkdir()
    with pytest.raises(InputError, match="holds no demo"):
        run_demo(tmp_path, DemoSettings(), overwrite=True)
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == [
        "data", "data/thesis.tex", "keep.txt", "runs"]


def test_the_interrupted_demo_line_says_how_to_continue():
    from segprep.cli.main import interrupted_line

    assert interrupted_line(["demo", "--out", "d"]).endswith("rerun the same command to continue the demo")
    assert interrupted_line(["demo", "--out", "d", "--overwrite"]).endswith(
        "rerun it without --overwrite to continue the demo")


def test_bad_setting_is_exit_2(tmp_path):
    for setting, problem in (("nonsense=1", "unknown demo setting"),
                             ("seed=-1", "demo setting seed must be a non-negative integer below 2**64, got -1")):
        r = demo("--out", tmp_path / "d", "--set", setting)
        assert r.returncode == 2 and problem in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert not (tmp_path / "d").exists()


def test_semantickitti_demo_with_a_given_sam_model(tmp_path, tiny_sam):
    """--format semantickitti, and --sam-model: the given model directory is checked and used, not exported
    (or changed), and the summary names it."""
    model = tiny_sam("hq")
    before = {p.name: p.read_bytes() for p in model.iterdir()}
    out = tmp_path / "kitti"
    r = demo("--out", out, "--format", "semantickitti", "--sam-model", model, *TINY)
    record = check_outputs(out, "semantickitti", r)
    assert "given hq tiny model (checksums verified), not exported" in r.stdout
    assert record["settings"]["sam_model"] == str(model.resolve()) and not (out / "sam-model").exists()
    assert f"(SAM masks; model {model.resolve()})" in r.stdout
    assert {p.name: p.read_bytes() for p in model.iterdir()} == before


def test_a_bad_sam_model_is_refused_before_anything_is_replaced(tmp_path):
    """Inside the demo directory, or not a model directory: one line, exit 2, even with --overwrite the demo
    directory is left as it was."""
    (tmp_path / "d" / "m").mkdir(parents=True)
    (tmp_path / "d" / "runs").mkdir()
    for model, problem in ((tmp_path / "d" / "m", "must be outside the demo directory"),
                           (tmp_path / "elsewhere", "elsewhere: missing")):
        r = demo("--out", tmp_path / "d", "--overwrite", "--sam-model", model)
        assert r.returncode == 2 and problem in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.count("\n") == 1 and sorted(p.name for p in (tmp_path / "d").iterdir()) == ["m", "runs"]


def test_settings_defaults_validate():
    s = DemoSettings()
    assert s.validate() is s and (s.sequences, s.scans, s.width) == (2, 3, 4)
    assert DemoSettings.from_overrides({"max_points": "none", "scans": "2"}).max_points is None
