"""`segprep export-sam` and model directories: files, metadata, the batched decoder, external data,
and the checks a model directory must pass to load."""

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("segment_anything")
pytest.importorskip("segment_anything_hq")
pytestmark = pytest.mark.xdist_group("tiny-sam")  # one worker exports and uses the tiny models

from typer.testing import CliRunner  # noqa: E402

from segprep.errors import InputError  # noqa: E402
from segprep.sam.model_dir import load_model_dir, preprocess, resized_shape, select_providers  # noqa: E402


@pytest.fixture(scope="module")
def models(tmp_path_factory, tiny_sam):
    """Copies of the run's tiny sam, tiny hq, and tiny sam with forced external data (conftest.tiny_sam)."""
    root = tmp_path_factory.mktemp("models")
    for name, d in (("sam", tiny_sam("sam")), ("hq", tiny_sam("hq")), ("sam_ext", tiny_sam("sam", external_data=True))):
        shutil.copytree(d, root / name)
    return root


def test_cli_export_writes_the_files_of_the_library_export(models, tmp_path):
    """`segprep export-sam --tiny` gives byte-identical files to the library call: the export is deterministic."""
    from segprep.cli.app import app
    from segprep.cli import sam  # noqa: F401  (registers export-sam)

    r = CliRunner().invoke(app, ["export-sam", "--tiny", "--variant", "hq", "--seed", "0", "--out", str(tmp_path / "hq")])
    assert r.exit_code == 0, r.output + repr(r.exception)
    assert "wrote hq tiny" in r.output
    ours, ref = (json.loads((d / "model.json").read_text()) for d in (tmp_path / "hq", models / "hq"))
    assert set(ours["checksums"]) == {"encoder.onnx", "decoder.onnx", "tiny_state_dict.pt", "tiny_config.json"}
    assert ours["checksums"] == ref["checksums"]


@pytest.mark.parametrize("variant", ["sam", "hq"])
def test_files_and_model_json(models, variant):
    d = models / variant
    meta = json.loads((d / "model.json").read_text())
    assert {p.name for p in d.iterdir()} == {"encoder.onnx", "decoder.onnx", "model.json", "tiny_config.json",
                                              "tiny_state_dict.pt"}
    assert meta["variant"] == variant and meta["model_type"] == "tiny" and meta["opset"] == 17
    assert set(meta["checksums"]) == {"encoder.onnx", "decoder.onnx", "tiny_state_dict.pt", "tiny_config.json"}
    assert meta["source"] == {"kind": "tiny", "seed": 0, "file": "tiny_state_dict.pt",
                              "sha256": meta["checksums"]["tiny_state_dict.pt"]}
    a = meta["architecture"]
    assert (a["encoder_embed_dim"], a["encoder_depth"], a["image_size"], a["patch_size"], a["prompt_embed_dim"]) == \
        (64, 2, 1024, 16, 256)
    p = meta["preprocessing"]
    assert p["target_length"] == 1024 and p["pixel_mean"] == [123.675, 116.28, 103.53]
    assert p["pixel_std"] == [58.395, 57.12, 57.375]
    assert meta["decoder"]["masks_per_prompt"] == (1 if variant == "hq" else 3)
    check = meta["export_check"]
    assert check["max_abs_error"] < 1e-4 and "tolerance" in check
    assert all(e["max_abs_error"] <= e["tolerance"] for e in check["errors"].values())
    assert meta["versions"]["segprep"]
    cfg = json.loads((d / "tiny_config.json").read_text())
    assert cfg == {"variant": variant, "seed": 0, "architecture": a}


@pytest.mark.parametrize("variant", ["sam", "hq"])
def test_decoder_batches(models, variant):
    m = load_model_dir(models / variant, provider="cpu")
    x, scale = preprocess(np.random.default_rng(0).integers(0, 256, (90, 160, 3), dtype=np.uint8))
    assert x.shape == (1, 3, 1024, 1024) and x.dtype == np.float32 and scale == 1024 / 160
    emb = m.encode(x)
    assert emb[0].shape == (1, 256, 64, 64)
    if variant == "hq":
        assert emb[1].shape == (1, 64, 64, 64)  # the first global block's output, (1, 64, 64, vit_dim)
    k = 1 if variant == "hq" else 3
    outs = {}
    for b in (1, 7):
        coords = np.zeros((b, 2, 2), np.float32)
        coords[:, 0] = np.linspace(10, 900, b)[:, None]
        labels = np.tile(np.array([[1, -1]], np.float32), (b, 1))
        logits, iou = m.decode(emb, coords, labels)
        assert logits.shape == (b, k, 256, 256) and iou.shape == (b, k)
        outs[b] = logits
    np.testing.assert_allclose(outs[1][0], outs[7][0], atol=1e-4)  # a prompt's masks do not depend on the batch


def test_official_model_rebuilds(models):
    import torch

    from segprep.sam.export import build_official_model

    model = build_official_model(models / "sam")
    m = load_model_dir(models / "sam", provider="cpu")
    x, _ = preprocess(np.full((64, 64, 3), 128, np.uint8))
    with torch.no_grad():
        ref = model.image_encoder(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(m.encode(x)[0], ref, atol=1e-4)


def test_external_data(models):
    d = models / "sam_ext"
    meta = json.loads((d / "model.json").read_text())
    assert (d / "encoder.onnx.data").is_file() and "encoder.onnx.data" in meta["checksums"]
    assert meta["encoder"]["external_data"] is True
    assert (d / "encoder.onnx").stat().st_size < 200_000  # the weights live in the .data file
    x, _ = preprocess(np.random.default_rng(1).integers(0, 256, (100, 100, 3), dtype=np.uint8))
    a = load_model_dir(d, provider="cpu").encode(x)[0]
    b = load_model_dir(models / "sam", provider="cpu").encode(x)[0]
    np.testing.assert_array_equal(a, b)  # same seed, same weights


def _copy(models, tmp_path, name="sam"):
    d = tmp_path / name
    shutil.copytree(models / name, d)
    return d


def test_missing_file_names_it(models, tmp_path):
    d = _copy(models, tmp_path)
    (d / "decoder.onnx").unlink()
    with pytest.raises(InputError) as e:
        load_model_dir(d)
    assert e.value.path == str(d / "decoder.onnx") and e.value.problem == "missing"
    with pytest.raises(InputError, match="model.json: missing"):
        load_model_dir(tmp_path)


def test_checksum_mismatch_names_it(models, tmp_path):
    d = _copy(models, tmp_path, "sam_ext")
    with open(d / "encoder.onnx.data", "r+b") as f:
        f.seek(1000)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(InputError) as e:
        load_model_dir(d)
    assert e.value.path == str(d / "encoder.onnx.data")
    assert e.value.problem.startswith("checksum mismatch (model.json says ")


@pytest.mark.parametrize("edit,named,problem", [
    (lambda m: m.update(variant="hq"), "decoder.onnx", "is a SAM decoder, model.json says variant 'hq'"),
    (lambda m: m["decoder"].update(masks_per_prompt=4), "model.json", "decoder.masks_per_prompt 4 is not decoder.onnx's 3"),
    (lambda m: m["preprocessing"].update(target_length=512), "model.json",
     "preprocessing.target_length 512 is not encoder.onnx's input size"),
    ("hq decoder", "decoder.onnx", "has inputs ['image_embeddings', 'interm_embeddings', 'point_coords', 'point_labels'], "
                                   "model.json says ['image_embeddings', 'point_coords', 'point_labels']")])
def test_a_model_json_that_disagrees_with_its_onnx_files_is_refused(models, tmp_path, edit, named, problem):
    """model.json has no checksum of its own: an edit, or a model file of another export with its checksum updated,
    is caught when the directory is opened (before: accepted, or a ValueError / 4-line onnxruntime error mid-job)."""
    from segprep.sam.model_dir import sha256_file

    d = _copy(models, tmp_path)
    meta = json.loads((d / "model.json").read_text())
    if edit == "hq decoder":
        shutil.copy(models / "hq" / "decoder.onnx", d / "decoder.onnx")
        meta["checksums"]["decoder.onnx"] = sha256_file(d / "decoder.onnx")
    else:
        edit(meta)
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(InputError) as e:
        load_model_dir(d)
    assert e.value.path == str(d / named) and problem in e.value.problem, e.value.message


def test_unknown_variant(models, tmp_path):
    d = _copy(models, tmp_path)
    meta = json.loads((d / "model.json").read_text())
    meta["variant"] = "mobile"
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(InputError) as e:
        load_model_dir(d)
    assert e.value.path == str(d / "model.json") and e.value.problem == "unknown variant 'mobile'"


def test_bad_inputs_are_input_errors(tmp_path):
    from segprep.sam.export import export_sam

    with pytest.raises(InputError, match="exactly one"):
        export_sam(tmp_path / "x", "sam")
    with pytest.raises(InputError, match="missing"):
        export_sam(tmp_path / "x", "sam", model_type="vit_b", checkpoint=tmp_path / "nope.pth")
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a PyTorch state dict"):
        export_sam(tmp_path / "x", "hq", model_type="vit_b", checkpoint=bad)
    with pytest.raises(InputError, match="unknown variant"):
        export_sam(tmp_path / "x", "mobile", tiny=True)
    assert not (tmp_path / "x").exists()
    with pytest.raises(InputError, match=r"--opset 99: this torch \(.*\) exports ONNX opsets up to \d+"):
        export_sam(tmp_path / "x", "sam", tiny=True, opset=99)
    mine = tmp_path / "mine"  # --overwrite replaces a model directory only: not a folder of somebody's files
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match=r"mine: is not a model directory \(no model.json\); not replacing it"):
        export_sam(mine, "sam", tiny=True, overwrite=True)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"] and not list(tmp_path.glob(".mine.*"))
    with pytest.raises(InputError, match="unknown provider 'gpu'"):
        select_providers("gpu")
    assert select_providers("cpu") == ["CPUExecutionProvider"]
    assert select_providers("auto")[-1] == "CPUExecutionProvider"


def test_a_model_directory_another_process_made_meanwhile_is_kept(tmp_path, monkeypatch):
    """Without --overwrite, what another export put at --out while this one built its own is kept (before, the
    swap replaced it), and this one is refused naming the path."""
    import segprep.sam.export as export

    out = tmp_path / "model"

    def export_and_be_overtaken(model, variant, model_type, arch, built, *rest):
        (built / "model.json").write_text("{}")
        out.mkdir()
        (out / "model.json").write_text('{"theirs": 1}')
        return {"checksums": {}}

    monkeypatch.setattr(export, "export_model", export_and_be_overtaken)
    with pytest.raises(InputError, match=r"model: was filled by another process while this one exported the model"):
        export.export_sam(out, "sam", tiny=True)
    assert [p.name for p in tmp_path.iterdir()] == ["model"] and (out / "model.json").read_text() == '{"theirs": 1}'


def test_resized_shape_matches_official():
    from segment_anything.utils.transforms import ResizeLongestSide

    for h, w in [(900, 1600), (225, 400), (1024, 1024), (375, 1242), (1242, 375), (333, 500)]:
        assert resized_shape(h, w) == ResizeLongestSide.get_preprocess_shape(h, w, 1024)


def test_preprocess_is_bit_exact(models):
    """Our numpy/PIL preprocessing equals SamPredictor.set_image's input to the encoder."""
    import torch
    from segment_anything.utils.transforms import ResizeLongestSide

    from segprep.sam.export import PIXEL_MEAN, PIXEL_STD

    rng = np.random.default_rng(4)
    for h, w in [(225, 400), (900, 1600), (1100, 700)]:
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        t = torch.as_tensor(ResizeLongestSide(1024).apply_image(img)).permute(2, 0, 1)[None]
        t = (t - torch.tensor(PIXEL_MEAN).view(-1, 1, 1)) / torch.tensor(PIXEL_STD).view(-1, 1, 1)
        ref = torch.nn.functional.pad(t, (0, 1024 - t.shape[-1], 0, 1024 - t.shape[-2])).numpy()
        np.testing.assert_array_equal(preprocess(img)[0], ref)


@pytest.mark.filterwarnings("ignore:Specified provider 'CUDAExecutionProvider'")  # onnxruntime's own, expected
def test_a_gpu_provider_that_does_not_start_is_an_error_not_a_silent_cpu_run(models, monkeypatch):
    """onnxruntime only logs a CUDA provider that fails to start (missing CUDA / cuDNN libraries) and runs
    on the CPU: asked for, that is an error naming the model file; under auto, a warning line."""
    import warnings

    import onnxruntime as ort

    from segprep.errors import SegprepWarning

    # this onnxruntime has no CUDA provider: listed as available, it fails to start exactly so
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    with pytest.raises(InputError, match="could not start CUDAExecutionProvider .* would run on CPUExecutionProvider"):
        load_model_dir(models / "sam", provider="cuda")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = load_model_dir(models / "sam", provider="auto")
    ours = [w for w in caught if issubclass(w.category, SegprepWarning)]
    assert len(ours) == 2 and all("encoder.onnx" in str(w.message) or "decoder.onnx" in str(w.message) for w in ours)
    assert m.encoder.get_providers() == m.decoder.get_providers() == ["CPUExecutionProvider"]


def _del(dotted):
    def edit(m):
        *parents, key = dotted.split(".")
        for p in parents:
            m = m[p]
        del m[key]
    return edit


def _set(dotted, value):
    def edit(m):
        *parents, key = dotted.split(".")
        for p in parents:
            m = m[p]
        m[key] = value
    return edit


@pytest.mark.parametrize("edit, problem", [
    (_set("format_version", 99), "format_version 99 is not supported (this segprep reads version 1); export the model "
                                 "again with `segprep export-sam`"),
    (_set("format_version", True), "format_version true is not supported"),
    (_del("format_version"), "format_version is missing"),
    (_del("decoder.masks_per_prompt"), "decoder.masks_per_prompt is missing"),
    (_set("decoder.masks_per_prompt", 3.0), "decoder.masks_per_prompt is 3.0, expected an integer > 0"),
    (_set("preprocessing.pixel_std", [0, 0, 0]), "preprocessing.pixel_std is [0, 0, 0], expected 3 numbers > 0"),
    (_set("preprocessing.pixel_std", [58.4, 57.1, float("nan")]), "preprocessing.pixel_std is [58.4, 57.1, NaN], "
                                                                   "expected 3 numbers > 0"),
    (_set("preprocessing.pixel_std", [58.4, 57.1]), "preprocessing.pixel_std is [58.4, 57.1], expected 3 numbers > 0"),
    (_set("preprocessing.pixel_mean", "grey"), "preprocessing.pixel_mean is \"grey\", expected 3 numbers in [0, 255]"),
    (_set("preprocessing.target_length", 0), "preprocessing.target_length is 0, expected an integer > 0"),
    (_set("preprocessing.target_length", 1024.0), "preprocessing.target_length is 1024.0, expected an integer > 0"),
    (_set("decoder.mask_threshold", "0"), "decoder.mask_threshold is \"0\", expected a finite number"),
    (_set("decoder.mask_threshold", float("inf")), "decoder.mask_threshold is Infinity, expected a finite number"),
    (_del("decoder.mask_threshold"), "decoder.mask_threshold is missing"),
    (_set("decoder.low_res_size", 0), "decoder.low_res_size is 0, expected an integer > 0"),
    (_set("decoder.low_res_size", 128), "decoder.low_res_size 128 is not 4 x encoder.onnx's embedding size 64"),
    (_set("encoder.inputs", "image"), "encoder.inputs is \"image\", expected a list of names"),
    (_del("encoder"), "'encoder' is missing or not an object"),
    (_set("source", []), "'source' is missing or not an object"),
    (_set("source.kind", "download"), "source.kind is \"download\", expected 'tiny' or 'checkpoint'"),
    (_del("model_type"), "model_type is missing"),
    (lambda m: m["checksums"].update({"encoder.onnx": 5}), 'checksums["encoder.onnx"] is 5, expected a sha256'),
    (lambda m: m["checksums"].update({"../model.json": m["checksums"]["encoder.onnx"]}),
     'checksums lists "../model.json", expected the name of a file of the model directory')])
def test_model_json_fields_are_checked_when_the_directory_is_opened(models, tmp_path, edit, problem):
    """Every field segprep reads from model.json: before, format_version 99 was accepted, a deleted field was a
    KeyError (exit 1), and a zero pixel_std gave masks of inf input with a numpy RuntimeWarning."""
    d = _copy(models, tmp_path)
    meta = json.loads((d / "model.json").read_text())
    edit(meta)
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(InputError) as e:
        load_model_dir(d, provider="cpu")
    assert e.value.path == str(d / "model.json") and e.value.problem.startswith(problem), e.value.message


@pytest.mark.parametrize("name", ["model.json", "decoder.onnx"])
def test_a_directory_in_place_of_a_model_file(models, tmp_path, name):
    d = _copy(models, tmp_path)
    (d / name).unlink()
    (d / name).mkdir()
    with pytest.raises(InputError) as e:
        load_model_dir(d, provider="cpu")
    assert (e.value.path, e.value.problem) == (str(d / name), "is a directory, not a file")


def test_masks_refuses_a_bad_model_json_in_one_line_writing_nothing(models, tmp_path):
    """Through the CLI (before: exit 0 for format_version 99 and for a zero pixel_std, its RuntimeWarning on two
    lines; exit 1 `KeyError: 'masks_per_prompt'`): exit 2, one line naming model.json, no masks group."""
    import cli_process

    def segprep(*args):
        return cli_process.run(args, cwd=tmp_path)

    assert segprep("synth", "--format", "nuscenes", "--out", "nu", "--scans", 1, "--image-scale", 0.25).returncode == 0
    assert segprep("calib", "--dataset", "nuscenes", "--root", "nu", "--store", "s.zarr").returncode == 0
    for edit, problem in [(_set("format_version", 99), "format_version 99 is not supported"),
                          (_del("decoder.masks_per_prompt"), "decoder.masks_per_prompt is missing"),
                          (_set("preprocessing.pixel_std", [0, 0, 0]), "preprocessing.pixel_std is [0, 0, 0]")]:
        d = tmp_path / "m2"
        shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(models / "sam", d)
        meta = json.loads((d / "model.json").read_text())
        edit(meta)
        (d / "model.json").write_text(json.dumps(meta))
        r = segprep("masks", "--dataset", "nuscenes", "--root", "nu", "--store", "s.zarr", "--model", "m2",
                    "--points-per-side", 2, "--provider", "cpu")
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.strip().splitlines() == [r.stderr.strip()], r.stderr
        assert r.stderr.startswith(f"error: m2/model.json: {problem}"), r.stderr
        assert not (tmp_path / "s.zarr" / "masks").exists()


def test_an_hq_checkpoint_is_refused_for_a_plain_sam(models):
    """Plain SAM loads every weight of an HQ-SAM checkpoint but the HQ decoder's own: `--variant sam` on one
    used to export plain SAM silently (exit 0; HQ's official loader is not strict either). SAM's official
    loader refuses such a file; segprep says which variant it is."""
    import torch

    from segprep.sam.export import build_model, load_checkpoint

    arch = json.loads((models / "hq" / "model.json").read_text())["architecture"]
    hq_file = models / "hq" / "tiny_state_dict.pt"
    with pytest.raises(InputError, match=r"tiny_state_dict.pt: is an HQ-SAM checkpoint \(25 HQ decoder weights, "
                                         r"e\.g\. mask_decoder\.hf_token\.weight\): use --variant hq$"):
        load_checkpoint(build_model("sam", arch), hq_file)
    assert load_checkpoint(build_model("hq", arch), hq_file) == []
    with pytest.raises(InputError, match=r"sam/tiny_state_dict.pt: is a plain SAM checkpoint \(25 HQ decoder weights "
                                         r"missing, e\.g\. mask_decoder\.hf_token\.weight\): use --variant sam$"):
        load_checkpoint(build_model("hq", arch), models / "sam" / "tiny_state_dict.pt")
    sam = build_model("sam", arch).state_dict()
    assert load_checkpoint(build_model("sam", arch), models / "sam" / "tiny_state_dict.pt") == []
    assert set(torch.load(hq_file, weights_only=True)) > set(sam)


def test_checkpoint_errors_say_what_is_wrong(models, tmp_path):
    """A directory given as --checkpoint is named as one (it was "missing"); a truncated file carries torch's
    reason (it was only "(RuntimeError)")."""
    from segprep.sam.export import export_sam

    (tmp_path / "dir.pth").mkdir()
    with pytest.raises(InputError, match=r"dir.pth: is a directory, not a file$"):
        export_sam(tmp_path / "x", "hq", model_type="vit_b", checkpoint=tmp_path / "dir.pth")
    cut = tmp_path / "cut.pth"
    cut.write_bytes((models / "hq" / "tiny_state_dict.pt").read_bytes()[:100_000])
    with pytest.raises(InputError, match=r"cut.pth: not a PyTorch state dict \(RuntimeError: .*central directory"):
        export_sam(tmp_path / "x", "hq", model_type="vit_b", checkpoint=cut)
    assert not (tmp_path / "x").exists()


def test_external_data_is_readable_as_the_onnx_file_is(tmp_path):
    """onnx writes the external-data file 0600 whatever the umask: another account could read encoder.onnx of a
    shared ViT-H directory but not its weights."""
    import os

    import torch

    from segprep.sam.export import _export_onnx

    umask = os.umask(0o022)
    try:
        files = _export_onnx(torch.nn.Linear(40, 40), (torch.zeros(1, 40),), tmp_path / "m.onnx", ["x"], ["y"], None,
                             17, external_data=True)
    finally:
        os.umask(umask)
    assert files == ["m.onnx", "m.onnx.data"]
    assert (tmp_path / "m.onnx.data").stat().st_mode & 0o777 == 0o644 == (tmp_path / "m.onnx").stat().st_mode & 0o777


def test_sessions_keep_no_cpu_memory_arena(models):
    """onnxruntime's CPU arena keeps a run's largest allocations and, with memory patterns, doubles them from the
    second image on (an HQ ViT-B encoder: 6.7 GiB resident instead of 1.0): neither session has one."""
    model = load_model_dir(models / "hq", provider="cpu")
    for sess in (model.encoder, model.decoder):
        assert sess.get_session_options().enable_cpu_mem_arena is False


def test_masks_of_an_image_without_any_mask(models):
    """`SamMaskGenerator.masks` (the un-painted masks) of an image where no mask passes the filters: an empty
    set, not a reshape error."""
    from segprep.masks.sam_generator import SamMaskGenerator

    gen = SamMaskGenerator(models / "sam", provider="cpu", points_per_side=2, pred_iou_thresh=1.0,
                           stability_score_thresh=1.0)
    found = gen.masks(np.zeros((90, 160, 3), np.uint8))
    assert found.masks.shape == (0, 90, 160) and found.area.shape == (0,) and len(found.iou) == 0


def test_a_checkpoint_of_another_model_type_names_the_one_it_is(models, tmp_path):
    """A ViT-B checkpoint given as --model-type vit_l (or the tiny model's type) does not fit; the line says which
    type its image encoder's width is (768 / 1024 / 1280: vit_b / vit_l / vit_h)."""
    import torch

    from segprep.sam.export import build_model, load_checkpoint

    arch = json.loads((models / "sam" / "model.json").read_text())["architecture"]
    torch.save(build_model("sam", {**arch, "encoder_embed_dim": 768, "encoder_num_heads": 12}).state_dict(),
               tmp_path / "wide.pth")
    with pytest.raises(InputError, match=r"wide.pth: does not fit this --variant/--model-type \(size mismatch for "
                                         r".*\); its image encoder is a vit_b: use --model-type vit_b$"):
        load_checkpoint(build_model("sam", arch), tmp_path / "wide.pth")
    wide = torch.load(tmp_path / "wide.pth", weights_only=True)
    wide["image_encoder.pos_embed"] = torch.zeros(1, 32, 32, 768)  # the model's own width, another image size
    with pytest.raises(InputError, match=r"wide.pth: does not fit this --variant/--model-type \(size mismatch for "
                                         r"[^;]*\)$"):  # no hint to pass the type it was given
        load_checkpoint(build_model("sam", {**arch, "encoder_embed_dim": 768, "encoder_num_heads": 12}),
                        tmp_path / "wide.pth", wide)
    with pytest.raises(InputError, match=r"tiny_state_dict.pt: does not fit this --variant/--model-type "
                                         r"\(size mismatch for [^;]*\)$"):  # a width of no official type
        load_checkpoint(build_model("sam", {**arch, "encoder_embed_dim": 768, "encoder_num_heads": 12}),
                        models / "sam" / "tiny_state_dict.pt")
