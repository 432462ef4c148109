"""`segprep eval` and `segprep predict`: the IoU metric, evaluation and prediction files end to end, bad input.

Uses the session's synthetic nuScenes / SemanticKITTI data of test_train.py and a one-step tiny run.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from segprep.errors import InputError
from segprep.labels import CLASSES, IGNORE, TRAIN_TO_RAW, num_classes
from test_train import segprep_cli, shared_data, tiny

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return shared_data(tmp_path_factory)



@pytest.fixture(scope="module")
def run(data, tmp_path_factory):
    from segprep.train.engine import train

    run_dir = tmp_path_factory.mktemp("eval") / "run"
    train(tiny(data, mode="sup-only", max_steps=1, max_points=1500), run_dir)
    return run_dir


# ---- the metric ---------------------------------------------------------------------------------

def test_iou_perfect_prediction_is_100_and_absent_classes_are_nan():
    from segprep.train.evaluate import confusion_matrix, iou_from_confusion

    g = np.random.default_rng(0)
    gt = g.choice([0, 3, 5, 15, IGNORE], size=5000).astype(np.uint8)
    pred = np.where(gt == IGNORE, g.integers(0, 16, gt.shape), gt)  # predictions at ignored points do not count
    cm = confusion_matrix(gt, pred, 16)
    assert cm.sum() == int((gt != IGNORE).sum()) and np.count_nonzero(cm - np.diag(np.diag(cm))) == 0
    iou, miou = iou_from_confusion(cm)
    assert miou == 100.0
    assert np.array_equal(np.flatnonzero(~np.isnan(iou)), [0, 3, 5, 15]) and np.all(iou[[0, 3, 5, 15]] == 1)


def test_iou_by_hand():
    from segprep.train.evaluate import confusion_matrix, iou_from_confusion

    gt = np.array([0, 0, 1, 1, 255, 2])
    pred = np.array([0, 1, 1, 1, 2, 1])
    cm = confusion_matrix(gt, pred, 4)
    want = np.zeros((4, 4), np.int64)  # rows ground truth, columns prediction (eval_<split>.npy); ignore skipped
    want[0, 0] = want[0, 1] = want[2, 1] = 1
    want[1, 1] = 2
    np.testing.assert_array_equal(cm, want)
    iou, miou = iou_from_confusion(cm)
    # class 0: TP 1, FN 1 -> 1/2; class 1: TP 2, FP 2 -> 1/2; class 2: FN 1 -> 0; class 3: absent -> NaN
    np.testing.assert_allclose(iou[:3], [0.5, 0.5, 0.0])
    assert math.isnan(iou[3]) and miou == pytest.approx(100 / 3)
    _, none = iou_from_confusion(np.zeros((3, 3)))
    assert math.isnan(none)


def test_eval_with_a_perfect_predictor_gives_100(data, run):
    from segprep.train.evaluate import evaluate

    r = evaluate(run, "nuscenes", data["n_root"], split="val", write=False,
                 predictor=lambda scan: np.where(scan.labels == IGNORE, 0, scan.labels))
    assert r["miou"] == 100.0 and r["accuracy"] == 100.0 and r["scans"] == 4
    assert all(v is None or v == 100.0 for v in r["iou"].values()) and r["classes_in_mean"] >= 5


# ---- end to end ----------------------------------------------------------------------------------

def test_eval_command(data, run):
    r = segprep_cli("eval", "--run", run, "--dataset", "nuscenes", "--root", data["n_root"], "--split", "val")
    assert r.returncode == 0, r.stderr
    assert "mIoU" in r.stdout and "driveable_surface" in r.stdout
    res = json.loads((run / "eval_val.json").read_text())
    cm = np.load(run / "eval_val.npy")
    assert cm.shape == (16, 16) and cm.dtype == np.int64 and cm.sum() == res["points_evaluated"] > 0
    assert res["scans"] == 4 and len(res["iou"]) == 16 and res["root"] == str(Path(data["n_root"]).resolve())
    assert res["points"] == res["points_evaluated"] + res["points_ignored"]
    vals = [v for v in res["iou"].values() if v is not None]
    assert res["classes_in_mean"] == len(vals) and res["miou"] == pytest.approx(np.mean(vals))
    assert res["model"]["mode"] == "sup-only" and res["model"]["step"] == 1


def test_eval_prints_its_result_before_a_write_that_fails(data, run, tmp_path):
    """A run directory eval cannot write (read-only, full; here a folder in place of eval_val.npy): the table is
    printed first, so a long evaluation is not lost with the files."""
    import shutil

    mine = tmp_path / "run"
    shutil.copytree(run, mine)
    (mine / "eval_val.npy").unlink(missing_ok=True)  # test_eval_command's
    (mine / "eval_val.npy" / "x").mkdir(parents=True)
    r = segprep_cli("eval", "--run", mine, "--dataset", "nuscenes", "--root", data["n_root"], "--split", "val")
    assert r.returncode != 0 and "mIoU" in r.stdout and "driveable_surface" in r.stdout
    [line] = r.stderr.splitlines()
    assert line.startswith(f"error: {mine / 'eval_val.npy'}: "), line


def test_predict_command_writes_nuscenes_lidarseg_files(data, run, tmp_path):
    from segprep.datasets import open_dataset
    from segprep.train.evaluate import predict_scan
    from segprep.train.model import load_inference_model

    out = tmp_path / "pred"
    r = segprep_cli("predict", "--run", run, "--dataset", "nuscenes", "--root", data["n_root"], "--out", out,
                    "--split", "val")
    assert r.returncode == 0, r.stderr
    reader = open_dataset("nuscenes", data["n_root"], split="val")
    files = sorted((out / "lidarseg" / "v1.0-mini").glob("*_lidarseg.bin"))
    assert len(files) == len(reader.scans) == 4
    model, _ = load_inference_model(run)
    raw_values = set(TRAIN_TO_RAW["nuscenes"].tolist())
    for info in reader.scans:
        path = out / "lidarseg" / "v1.0-mini" / f"{info.id}_lidarseg.bin"
        got = np.fromfile(path, dtype=np.uint8)
        scan = reader.load(info)
        assert got.size == path.stat().st_size == len(scan.points)
        assert set(np.unique(got).tolist()) <= raw_values
        if info is reader.scans[0]:
            pred = predict_scan(model, scan.points, torch.device("cpu"))
            assert np.array_equal(got, TRAIN_TO_RAW["nuscenes"][pred])


def test_the_challenge_layout_is_what_the_nuscenes_devkit_validates_and_scores(run, tmp_path):
    """--format challenge on a synthetic v1.0-mini holding both mini_val scenes: the official devkit's
    validate_submission accepts the folder and its LidarSegEval gives segprep eval's IoU per class."""
    pytest.importorskip("nuscenes")
    from nuscenes.eval.lidarseg.evaluate import LidarSegEval
    from nuscenes.eval.lidarseg.validate_submission import validate_submission
    from nuscenes.nuscenes import NuScenes

    from segprep.train.evaluate import evaluate

    root, out = tmp_path / "n", tmp_path / "results"
    r = segprep_cli("synth", "--format", "nuscenes", "--out", root, "--scans", 1, "--sequences", 4,
                    "--image-scale", 0.25)  # scene-0061, scene-0103, scene-0553, scene-0916
    assert r.returncode == 0, r.stderr
    r = segprep_cli("predict", "--run", run, "--dataset", "nuscenes", "--root", root, "--out", out,
                    "--split", "mini_val", "--format", "challenge")
    assert r.returncode == 0, r.stderr
    assert "lidarseg/mini_val/<token>_lidarseg.bin (uint8 class 1-16), mini_val/submission.json" in r.stdout
    meta = json.loads((out / "mini_val" / "submission.json").read_text())["meta"]
    assert meta["use_lidar"] and not meta["use_camera"] and not meta["use_external"]  # a sup-only run
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    validate_submission(nusc, str(out), "mini_val")  # raises AssertionError on any fault
    theirs = LidarSegEval(nusc, str(out), "mini_val").evaluate()
    ours = evaluate(run, "nuscenes", root, split="mini_val", write=False)
    for c in CLASSES["nuscenes"]:
        t, o = theirs["iou_per_class"][c], ours["iou"][c]
        assert (o is None and math.isnan(t)) or 100 * t == pytest.approx(o, abs=1e-4), c
    assert 100 * theirs["miou"] == pytest.approx(ours["miou"], abs=1e-4)
    # every class: the ground truth written as a prediction (ignored points as any class) scores 100
    from segprep.datasets import open_dataset
    from segprep.train.predict import prediction_path, write_prediction

    reader = open_dataset("nuscenes", root, split="mini_val")
    present = set()
    for info in reader.scans:
        labels = reader.load(info).labels
        present |= set(np.unique(labels[labels != IGNORE]).tolist())
        write_prediction(prediction_path(out, "nuscenes", info.id, reader.version, "challenge", "mini_val"),
                         "nuscenes", np.where(labels == IGNORE, 0, labels), "challenge")
    perfect = LidarSegEval(nusc, str(out), "mini_val").evaluate()
    assert len(present) >= 8 and perfect["miou"] == 1.0
    assert {c for c in CLASSES["nuscenes"] if perfect["iou_per_class"][c] == 1.0} == {
        CLASSES["nuscenes"][i] for i in present}
    with pytest.raises(InputError, match="per evaluation set"):
        from segprep.train.predict import predict_run

        predict_run(run, "nuscenes", root, tmp_path / "o", split="all", layout="challenge")
    with pytest.raises(InputError, match="per mini split"):  # the devkit's val names scenes mini lacks
        predict_run(run, "nuscenes", root, tmp_path / "o", split="val", layout="challenge")


def test_predict_writes_kitti_labels(data, tmp_path):
    from segprep.datasets import open_dataset
    from segprep.train.model import SegmentationModel, save_inference_model
    from segprep.train.predict import predict_run
    from segprep.voxel_grid import VoxelGrid

    torch.manual_seed(0)
    model = SegmentationModel(19, width=4, backend="torch", nerf=False)
    run = tmp_path / "run"
    run.mkdir()
    save_inference_model(model, run / "model.pt", {"dataset": "semantickitti", "num_classes": 19,
                                                   "classes": CLASSES["semantickitti"],
                                                   "grid": VoxelGrid.preset("semantickitti").to_json()})
    s = predict_run(run, "semantickitti", data["k_root"], tmp_path / "out", split="train", device="cpu")
    reader = open_dataset("semantickitti", data["k_root"], split="train")
    assert s["scans"] == len(reader.scans) == 2
    inv = set(TRAIN_TO_RAW["semantickitti"].tolist())
    for info in reader.scans:
        seq, frame = info.id.split("/")
        path = tmp_path / "out" / "sequences" / seq / "predictions" / f"{frame}.label"
        got = np.fromfile(path, dtype=np.uint32)
        assert got.size * 4 == path.stat().st_size and got.size == len(reader.load(info).points)
        assert set(np.unique(got).tolist()) <= inv  # learning_map_inv values, instance bits 0


def test_scribblekitti_is_scored_on_its_full_labels_and_predicted_without_scribbles(tmp_path):
    """The scribbles are training's annotation: eval (and validation) of any split scores the full labels/, as for
    SemanticKITTI (before: a train split was scored on its ~8 % scribbled points, told nowhere); predict reads no
    label and needs no scribbles/ folder (before: refused without one)."""
    import shutil

    from segprep.datasets import open_dataset
    from segprep.synth.kitti import write_kitti
    from segprep.train.evaluate import evaluate
    from segprep.train.model import SegmentationModel, save_inference_model
    from segprep.train.predict import predict_run
    from segprep.voxel_grid import VoxelGrid

    root = tmp_path / "sk"
    write_kitti(root, scans=2, sequences=1, image_scale=0.1, scribbles=True)  # sequence 00: train, scribbled
    torch.manual_seed(0)
    run = tmp_path / "run"
    run.mkdir()
    save_inference_model(SegmentationModel(19, width=4, backend="torch", nerf=False), run / "model.pt",
                         {"dataset": "scribblekitti", "num_classes": 19, "classes": CLASSES["scribblekitti"],
                          "grid": VoxelGrid.preset("scribblekitti").to_json()})
    full = open_dataset("semantickitti", root, split="train", cameras=False)
    labeled = sum(int(np.count_nonzero(full.load(i).labels != IGNORE)) for i in full.scans)
    scribbled = open_dataset("scribblekitti", root, split="train", cameras=False)
    assert sum(int(np.count_nonzero(scribbled.load(i).labels != IGNORE)) for i in scribbled.scans) < labeled / 5
    r = evaluate(run, "scribblekitti", root, split="train", write=False,
                 predictor=lambda scan: np.where(scan.labels == IGNORE, 0, scan.labels))
    assert r["points_evaluated"] == labeled and r["miou"] == 100.0
    shutil.rmtree(root / "sequences" / "00" / "scribbles")
    s = predict_run(run, "scribblekitti", root, tmp_path / "out", split="train", device="cpu")
    assert s["scans"] == 2 and len(list((tmp_path / "out" / "sequences" / "00" / "predictions").iterdir())) == 2


# ---- bad input ------------------------------------------------------------------------------------

def test_eval_and_predict_refuse_bad_input(data, run, tmp_path):
    from segprep.train.evaluate import evaluate
    from segprep.train.predict import predict_run

    (tmp_path / "empty").mkdir()
    r = segprep_cli("eval", "--run", tmp_path / "empty", "--dataset", "nuscenes", "--root", data["n_root"])
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no inference model" in r.stderr, r.stderr
    for name in ("checkpoint.pt", "config.json"):  # a run's other files: torch's message would run on for lines
        r = segprep_cli("eval", "--run", run / name, "--dataset", "nuscenes", "--root", data["n_root"])
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert r.stderr == f"error: {run / name}: is not an inference model: pass the run directory or its model.pt\n"
    for content, problem in ((b"garbage" * 10, "UnpicklingError: not a PyTorch file segprep wrote"),
                             (b"", "EOFError: empty or cut short")):  # not torch's advice to unpickle unsafely
        (tmp_path / "bad.pt").write_bytes(content)
        with pytest.raises(InputError, match=rf"bad.pt: cannot read the model \({problem}\)$"):
            evaluate(tmp_path / "bad.pt", "nuscenes", data["n_root"])
    with pytest.raises(InputError, match="trained on nuscenes"):
        evaluate(run, "semantickitti", data["k_root"], split="train")
    with pytest.raises(InputError, match="no inference model"):
        predict_run(tmp_path / "empty", "nuscenes", data["n_root"], tmp_path / "o")
    with pytest.raises(InputError, match="no labeled scans|does not belong"):
        evaluate(run, "nuscenes", data["n_root"], split="test")
    assert num_classes("nuscenes") == 16


def test_predict_refuses_to_write_over_the_datasets_labels(data, run, tmp_path):
    """nuScenes predictions go where its ground truth lives (lidarseg/<version>/): --out ROOT, or an --out whose
    lidarseg/ is the root's (a link), is one line, exit 2, every label file unchanged."""
    import shutil

    root = tmp_path / "root"
    shutil.copytree(data["n_root"], root)
    labels = {p: p.read_bytes() for p in (root / "lidarseg").rglob("*.bin")}
    assert labels
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / "lidarseg").symlink_to(root / "lidarseg")
    for out, problem in ((root, "is the dataset root"), (linked, "is a label file of the dataset")):
        r = segprep_cli("predict", "--run", run, "--dataset", "nuscenes", "--root", root, "--out", out,
                        "--split", "val")
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and problem in r.stderr, r.stderr
    assert {p: p.read_bytes() for p in (root / "lidarseg").rglob("*.bin")} == labels
    # KITTI's predictions/ beside labels/ is that dataset's own layout: --out ROOT is fine there
    k = tmp_path / "k"
    shutil.copytree(data["k_root"], k)
    from segprep.datasets import open_dataset
    from segprep.train.predict import refuse_label_targets

    refuse_label_targets(open_dataset("semantickitti", k, split="all", cameras=False), k, "dataset", "all")


def test_scan_loader_threads_read_ahead_in_order_and_raise_a_bad_scan_at_its_turn(data, tmp_path):
    """eval / predict / validation read scans in threads (no fork mid-run): the scans come in order, as read
    inline; a scan that cannot be read raises its InputError when its turn comes, after the ones before it;
    closing the loader early ends its threads."""
    import shutil
    import threading

    from segprep.datasets import open_dataset
    from segprep.train.evaluate import scan_loader

    root = tmp_path / "root"
    shutil.copytree(data["n_root"], root)
    reader = open_dataset("nuscenes", root, split="val", cameras=False)
    scans = reader.scans[:4]
    assert len(scans) == 4
    inline = list(scan_loader(reader, scans))
    got = list(scan_loader(reader, scans, workers=2))
    assert [i.id for i, _ in got] == [i.id for i, _ in inline] == [i.id for i in scans]
    assert all(np.array_equal(a.points, b.points) and np.array_equal(a.labels, b.labels)
               for (_, a), (_, b) in zip(got, inline))

    (root / scans[3].lidar).write_bytes(b"\0" * 7)  # not a whole point
    seen = []
    with pytest.raises(InputError, match=re.escape(str(root / scans[3].lidar))):
        for info, _ in scan_loader(reader, scans, workers=2):
            seen.append(info.id)
    assert seen == [i.id for i in scans[:3]]

    before = threading.active_count()
    loader = scan_loader(reader, scans, workers=3)
    next(loader)
    assert threading.active_count() > before
    loader.close()
    assert threading.active_count() == before


def test_a_short_label_file_stops_eval_before_its_first_scan_and_is_no_concern_of_predict(data, run, tmp_path):
    import shutil

    from segprep.datasets import open_dataset
    from segprep.train.evaluate import evaluate
    from segprep.train.predict import predict_run

    root = tmp_path / "root"
    shutil.copytree(data["n_root"], root)
    last = open_dataset("nuscenes", root, split="val").scans[-1]
    label = root / last.label
    label.write_bytes(label.read_bytes()[:-3])
    seen = []

    def progress(it):
        for x in it:
            seen.append(x)
            yield x

    with pytest.raises(InputError, match="has \\d+ labels but .* has \\d+ points") as e:
        evaluate(run, "nuscenes", root, progress=progress)
    assert e.value.path == str(label) and seen == []  # refused up front, not after predicting the other scans
    s = predict_run(run, "nuscenes", root, tmp_path / "pred")
    assert s["scans"] == 4 and s["points"] == sum(p.stat().st_size for p in (tmp_path / "pred").rglob("*.bin"))


def test_a_split_whose_scans_are_not_all_labeled_is_evaluated_on_the_labeled_ones_with_a_warning(data, tmp_path):
    """A KITTI split whose sequences lost some label files: the mIoU is of part of the split, which was said only by
    the scan count in the table's header. Now a warning line says how many scans have no label file."""
    import shutil

    from segprep.errors import SegprepWarning
    from segprep.train.evaluate import labeled_split

    root = tmp_path / "k"
    shutil.copytree(data["k_root"], root)
    _, scans = labeled_split("semantickitti", root, None, "all")  # (val: one scan)
    (root / scans[0].label).unlink()
    with pytest.warns(SegprepWarning, match=rf"1 of the {len(scans)} scans of split .all. have no label file; "
                                            rf"evaluating on the other {len(scans) - 1}"):
        _, left = labeled_split("semantickitti", root, None, "all")
    assert [s.id for s in left] == [s.id for s in scans[1:]]


# ---- LiDAR only ------------------------------------------------------------------------------------

def _without_images(src, dst, pattern: str):
    """A copy of the dataset root `src` with every camera image (files matching `pattern`) left out."""
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(pattern))
    assert not list(dst.rglob(pattern))
    return dst


def test_rays_train_eval_predict_need_no_camera_image(data, tmp_path):
    """Everything camera-side after calib / masks comes from the store: on a dataset root without a single
    image, rays gives the same bytes, and train (nerf), eval and predict run; KITTI eval and predict too."""
    import shutil

    from segprep.store import open_store

    n_root = _without_images(data["n_root"], tmp_path / "nuscenes", "*.jpg")
    store = tmp_path / "n.zarr"
    shutil.copytree(data["n_store"], store)
    r = segprep_cli("rays", "--dataset", "nuscenes", "--root", n_root, "--store", store, "--min-cover", "--overwrite")
    assert r.returncode == 0, r.stderr
    ours, ref = open_store(store)["rays"], open_store(data["n_store"])["rays"]
    for name in ("uv", "direction", "segment"):
        assert np.array_equal(ours[name][...], ref[name][...], equal_nan=name != "segment"), name
    from segprep.train.engine import train
    from segprep.train.evaluate import evaluate
    from segprep.train.model import SegmentationModel, save_inference_model
    from segprep.train.predict import predict_run
    from segprep.voxel_grid import VoxelGrid

    run = tmp_path / "run"  # in-process from here on: the CLI only parses options (test_train, tests above)
    train(tiny(data, root=str(n_root), store=str(store), max_steps=1, max_points=1500), run)
    assert evaluate(run, "nuscenes", n_root, split="train", device="cpu")["miou"] is not None
    predict_run(run, "nuscenes", n_root, tmp_path / "pred", split="train", device="cpu")

    k_root = _without_images(data["k_root"], tmp_path / "kitti", "*.png")
    krun = tmp_path / "krun"
    krun.mkdir()
    torch.manual_seed(0)
    save_inference_model(SegmentationModel(19, width=4, backend="torch", nerf=False), krun / "model.pt",
                         {"dataset": "semantickitti", "num_classes": 19, "classes": CLASSES["semantickitti"],
                          "grid": VoxelGrid.preset("semantickitti").to_json()})
    assert evaluate(krun, "semantickitti", k_root, split="train", device="cpu")["miou"] is not None
    predict_run(krun, "semantickitti", k_root, tmp_path / "kpred", split="train", device="cpu")
    assert len(list((tmp_path / "kpred").rglob("*.label"))) == 2



def _edited_model(run, dst, edit):
    """A copy of RUN's directory whose model.pt document went through `edit`; returns its model.pt."""
    import shutil

    shutil.copytree(run, dst)
    doc = torch.load(dst / "model.pt", weights_only=True)
    edit(doc)
    torch.save(doc, dst / "model.pt")
    return dst / "model.pt"


def test_a_model_file_whose_weights_do_not_fit_is_one_line_naming_it(data, run, tmp_path):
    """A key missing or unexpected, a tensor of another shape, a class head of another dataset: InputError
    naming model.pt, one line, exit 2 (not torch's RuntimeError over several lines, exit 1)."""
    from segprep.train.evaluate import evaluate
    from segprep.train.predict import predict_run

    sd = torch.load(run / "model.pt", weights_only=True)["state_dict"]
    first, n = next(iter(sd)), len(sd)
    path = _edited_model(run, tmp_path / "missing", lambda d: d["state_dict"].pop(first))
    r = segprep_cli("eval", "--run", path.parent, "--dataset", "nuscenes", "--root", data["n_root"])
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr == (f"error: {path}: the weights do not fit the Cylinder3D: 1 of its {n} keys missing "
                        f"(first: {first})\n")
    head, bias = "net.cylinder_3d_spconv_seg.logits.weight", "net.cylinder_3d_spconv_seg.logits.bias"

    def fifteen_classes(doc):  # the weights' own head counts where the meta does not list the classes
        del doc["meta"]["classes"]
        doc["state_dict"].update({k: doc["state_dict"][k][:15].clone() for k in (head, bias)})

    for name, edit, problem in (
            ("extra", lambda d: d["state_dict"].update({"net.extra.weight": torch.zeros(1)}),
             r"do not fit the Cylinder3D: 1 unexpected key \(first: net\.extra\.weight\)"),
            ("shape", lambda d: d["state_dict"].update({first: torch.zeros(3)}),
             rf"{re.escape(first)} has shape \(3,\) where the model has \(\d+,\) \(1 of its {n} tensors differ\)"),
            ("no head", lambda d: d["state_dict"].pop(head), rf"no tensor {head}, which gives its number of classes"),
            ("classes", fifteen_classes, "the model's class head has 15 classes, nuscenes has 16"),
            ("no weights", lambda d: d.pop("state_dict"), "holds no state_dict")):
        path = _edited_model(run, tmp_path / name, edit)
        for call in (lambda: evaluate(path.parent, "nuscenes", data["n_root"], device="cpu", write=False),
                     lambda: predict_run(path, "nuscenes", data["n_root"], tmp_path / "out", device="cpu")):
            with pytest.raises(InputError, match=problem) as e:
                call()
            assert e.value.path == str(path) and "\n" not in e.value.message, (name, e.value.message)
    assert not (tmp_path / "out").exists()
    with pytest.raises(InputError, match="trained on nuscenes") as e:  # another dataset's model names the file too
        evaluate(run, "semantickitti", data["k_root"], split="train")
    assert e.value.path == str(run / "model.pt")


def test_a_model_of_another_width_is_loaded_at_its_own_width(tmp_path):
    """The width, like the classes, comes from the weights: a model.pt of width 8 gives a width-8 model."""
    from segprep.train.model import SegmentationModel, load_inference_model, save_inference_model

    save_inference_model(SegmentationModel(16, width=8, backend="torch", nerf=False), tmp_path / "model.pt",
                         {"dataset": "nuscenes", "classes": CLASSES["nuscenes"]})
    model, _ = load_inference_model(tmp_path, backend="torch")
    assert (model.width, model.num_classes) == (8, 16)
