"""A SAM / HQ-SAM model directory written by `segprep export-sam`: load, verify, run.

Layout of a model directory::

    model.json          what was exported and how (see `export.py`), sha256 of every file below
    encoder.onnx        (1, 3, 1024, 1024) float32 preprocessed image -> image_embeddings (1, 256, 64, 64)
                        [HQ also -> interm_embeddings (1, 64, 64, C): the ViT output after its first
                        global-attention block, the only one HQ-SAM's decoder reads]
    encoder.onnx.data   ONNX external data, present when the encoder is too big for one protobuf (vit_h)
    decoder.onnx        image_embeddings (1, 256, 64, 64) [, interm_embeddings], point_coords (B, N, 2),
                        point_labels (B, N) -> low_res_logits (B, K, 256, 256), iou_predictions (B, K);
                        K = 3 (SAM, multimask) or 1 (HQ: best SAM token by IoU + HQ token)
    tiny_config.json    (tiny models only) the seed and architecture of a random tiny model
    tiny_state_dict.pt  (tiny models only) its weights, to rebuild it with the official package

Preprocessing happens outside the graphs, in numpy, exactly as the official `SamPredictor.set_image`:
resize the longest side to 1024 with PIL bilinear (what torchvision's `resize(to_pil_image(x))` calls;
new size int(x * s + 0.5)), subtract the mean and divide by the std (0-255 RGB, float32), zero-pad
right and bottom to 1024 x 1024. PIL rather than cv2: PIL is bit-identical to the official path
(tests/test_sam_export.py), while cv2.INTER_LINEAR does not antialias when shrinking: on a 1600 x 900
street image -> 1024 x 576 it differs by up to 66 grey levels (mean 0.36) at edges; when enlarging
(400 x 225 -> 1024 x 576) by at most 1, which moved no mask of the tiny test model (best IoU >= 0.999).

Runtime needs onnxruntime, numpy and PIL only; torch is used only for IO binding on a GPU.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from segprep.errors import InputError, SegprepWarning, file_stat

MODEL_JSON = "model.json"
FORMAT = "segprep-sam-onnx"
FORMAT_VERSION = 1  # of model.json: what export.py writes, the only one read_model_json accepts
VARIANTS = ("sam", "hq")
PROVIDERS = {"cpu": "CPUExecutionProvider", "cuda": "CUDAExecutionProvider", "tensorrt": "TensorrtExecutionProvider"}


def sha256_file(path: str | Path, chunk: int = 1 << 24) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def resized_shape(h: int, w: int, target_length: int = 1024) -> tuple[int, int]:
    """(new_h, new_w) with the longest side `target_length`, as ResizeLongestSide.get_preprocess_shape."""
    scale = target_length * 1.0 / max(h, w)
    return int(h * scale + 0.5), int(w * scale + 0.5)


def preprocess(image_rgb: np.ndarray, target_length: int = 1024,
               pixel_mean=(123.675, 116.28, 103.53), pixel_std=(58.395, 57.12, 57.375)) -> tuple[np.ndarray, float]:
    """uint8 (H, W, 3) RGB -> ((1, 3, T, T) float32 normalised and zero-padded, scale T / max(H, W)).

    The resized size is `resized_shape(H, W, T)`; points map by new/old per axis (`scale_points`).
    """
    from PIL import Image

    if image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {image_rgb.dtype} {image_rgb.shape}")
    h, w = image_rgb.shape[:2]
    new_h, new_w = resized_shape(h, w, target_length)
    resized = np.asarray(Image.fromarray(np.ascontiguousarray(image_rgb)).resize((new_w, new_h), Image.BILINEAR))
    x = np.zeros((1, 3, target_length, target_length), np.float32)
    mean = np.asarray(pixel_mean, np.float32)[:, None, None]
    std = np.asarray(pixel_std, np.float32)[:, None, None]
    x[0, :, :new_h, :new_w] = (resized.transpose(2, 0, 1).astype(np.float32) - mean) / std
    return x, target_length * 1.0 / max(h, w)


def select_providers(provider: str = "auto") -> list[str]:
    """onnxruntime providers for --provider auto|cpu|cuda|tensorrt (auto: CUDA when available, else CPU).

    auto never picks TensorRT: its engines are built per input shape (minutes for vit_h); ask for it.
    """
    import onnxruntime as ort

    available = ort.get_available_providers()
    if provider == "auto":
        return (["CUDAExecutionProvider"] if "CUDAExecutionProvider" in available else []) + ["CPUExecutionProvider"]
    if provider not in PROVIDERS:
        raise InputError(None, f"unknown provider '{provider}' (choose auto, cpu, cuda or tensorrt)")
    name = PROVIDERS[provider]
    if name not in available:
        raise InputError(None, f"provider '{provider}' is not available in this onnxruntime (it has {', '.join(available)})")
    chain = {"cpu": [], "cuda": ["CPUExecutionProvider"],
             "tensorrt": ["CUDAExecutionProvider", "CPUExecutionProvider"]}[provider]
    return [name] + [p for p in chain if p in available]


def _integer(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)  # JSON true is no number, though Python's True == 1


def _number(v) -> bool:  # finite: Python's json reads NaN, Infinity and 1e400 (inf) too
    return (_integer(v) or isinstance(v, float)) and math.isfinite(v)


def _rgb(ok):
    return lambda v: isinstance(v, list) and len(v) == 3 and all(_number(x) and ok(x) for x in v)


def _names(v) -> bool:
    return isinstance(v, list) and all(isinstance(x, str) for x in v)


def _sha256(v) -> bool:
    return isinstance(v, str) and re.fullmatch("[0-9a-f]{64}", v) is not None


def _file_name(v) -> bool:  # of a file in the model directory: verify_files reads no other
    return isinstance(v, str) and v not in ("", ".", "..") and Path(v).name == v and "\\" not in v


# Every field of model.json `segprep masks` reads, with what it must be (the others are for people: resize, prompt ...):
# an edited or foreign file is refused when the directory is opened, not mid-job with a KeyError, or masks computed
# from inf (a zero pixel_std). The objects these lie in are checked first.
FIELDS = (
    ("model_type", lambda v: isinstance(v, str) and v != "", "a model type name"),
    ("preprocessing.target_length", lambda v: _integer(v) and v > 0, "an integer > 0"),
    ("preprocessing.pixel_mean", _rgb(lambda x: 0 <= x <= 255), "3 numbers in [0, 255] (of 0-255 RGB)"),
    ("preprocessing.pixel_std", _rgb(lambda x: x > 0), "3 numbers > 0"),
    ("encoder.inputs", _names, "a list of names"),
    ("encoder.outputs", _names, "a list of names"),
    ("decoder.inputs", _names, "a list of names"),
    ("decoder.outputs", _names, "a list of names"),
    ("decoder.masks_per_prompt", lambda v: _integer(v) and v > 0, "an integer > 0"),
    ("decoder.low_res_size", lambda v: _integer(v) and v > 0, "an integer > 0"),
    ("decoder.mask_threshold", _number, "a finite number"),
    ("source.kind", lambda v: v in ("tiny", "checkpoint"), "'tiny' or 'checkpoint'"),
    ("source.file", _file_name, "a file name"),
    ("source.sha256", _sha256, "a sha256 (64 hex digits)"),
)


def _shown(v) -> str:
    text = json.dumps(v)
    return text if len(text) <= 80 else text[:77] + "..."


def read_model_json(path: str | Path) -> dict:
    """model.json of a model directory, checked for every field `segprep masks` reads (FIELDS): presence, type,
    range (the benchmarks' `build_official_model` also reads architecture and source.path)."""
    path = Path(path)
    mj = path / MODEL_JSON
    if not path.is_dir():
        raise InputError(path, "missing" if not path.exists() else "not a directory")
    file_stat(mj, "missing")
    try:
        meta = json.loads(mj.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(mj, f"not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise InputError(mj, f"not a segprep model directory (format is not '{FORMAT}')")
    if "format_version" not in meta:
        raise InputError(mj, "format_version is missing")
    if not (_integer(meta["format_version"]) and meta["format_version"] == FORMAT_VERSION):  # a newer segprep's
        raise InputError(mj, f"format_version {_shown(meta['format_version'])} is not supported (this segprep reads "
                             f"version {FORMAT_VERSION}); export the model again with `segprep export-sam`")
    if meta.get("variant") not in VARIANTS:
        raise InputError(mj, f"unknown variant '{meta.get('variant')}'")
    for key in ("checksums", "architecture", "preprocessing", "encoder", "decoder", "source"):
        if not isinstance(meta.get(key), dict):
            raise InputError(mj, f"'{key}' is missing or not an object")
    for dotted, ok, what in FIELDS:
        *parents, key = dotted.split(".")
        where = meta
        for name in parents:
            where = where[name]
        if key not in where:
            raise InputError(mj, f"{dotted} is missing")
        if not ok(where[key]):
            raise InputError(mj, f"{dotted} is {_shown(where[key])}, expected {what}")
    for name, digest in meta["checksums"].items():
        if not _file_name(name):
            raise InputError(mj, f"checksums lists {_shown(name)}, expected the name of a file of the model directory")
        if not _sha256(digest):
            raise InputError(mj, f"checksums[{_shown(name)}] is {_shown(digest)}, expected a sha256 (64 hex digits)")
    return meta


def verify_files(path: str | Path, meta: dict) -> None:
    """Every file model.json lists exists and has its sha256."""
    for name, digest in meta["checksums"].items():
        f = Path(path) / name
        file_stat(f, "missing")
        if sha256_file(f) != digest:
            raise InputError(f, f"checksum mismatch (model.json says {digest[:12]}...)")


@dataclass
class SamModel:
    """ONNX encoder + decoder of one model directory, with its metadata."""

    path: Path
    meta: dict
    encoder: object  # onnxruntime.InferenceSession
    decoder: object

    @property
    def variant(self) -> str:
        return self.meta["variant"]

    @property
    def model_type(self) -> str:
        return self.meta["model_type"]

    @property
    def masks_per_prompt(self) -> int:
        return int(self.meta["decoder"]["masks_per_prompt"])

    @property
    def target_length(self) -> int:
        return int(self.meta["preprocessing"]["target_length"])

    @property
    def mask_threshold(self) -> float:
        return float(self.meta["decoder"]["mask_threshold"])

    @property
    def on_gpu(self) -> bool:
        return self.encoder.get_providers()[0] in ("CUDAExecutionProvider", "TensorrtExecutionProvider")

    def preprocess(self, image_rgb: np.ndarray) -> tuple[np.ndarray, float]:
        p = self.meta["preprocessing"]
        return preprocess(image_rgb, p["target_length"], p["pixel_mean"], p["pixel_std"])

    def encode(self, x: np.ndarray) -> list[np.ndarray]:
        """Preprocessed (1, 3, T, T) -> [image_embeddings] (+ [interm_embeddings] for HQ), numpy."""
        return self.encoder.run(None, {"image": x})

    def decode(self, embeddings: list[np.ndarray], coords: np.ndarray, labels: np.ndarray) -> list[np.ndarray]:
        """Embeddings from `encode`, (B, N, 2) coords in the T-frame, (B, N) labels -> [logits, iou], numpy."""
        feeds = dict(zip(self.embedding_names, embeddings))
        feeds.update(point_coords=coords.astype(np.float32, copy=False), point_labels=labels.astype(np.float32, copy=False))
        return self.decoder.run(None, feeds)

    @property
    def embedding_names(self) -> list[str]:
        return [o.name for o in self.encoder.get_outputs()]

    # -- torch tensors, bound in place (IO binding): embeddings and logits never leave the device --

    def encode_torch(self, x):
        """(1, 3, T, T) torch tensor -> list of torch tensors on x's device."""
        import torch

        outs = [torch.empty(_static_shape(o), dtype=torch.float32, device=x.device) for o in self.encoder.get_outputs()]
        self._run_bound(self.encoder, {"image": x}, dict(zip(self.embedding_names, outs)))
        return outs

    def decode_torch(self, embeddings, coords, labels):
        """Torch tensors on one device -> [logits (B, K, 256, 256), iou (B, K)] torch tensors there."""
        import torch

        b, k = coords.shape[0], self.masks_per_prompt
        side = int(self.meta["decoder"]["low_res_size"])
        logits = torch.empty((b, k, side, side), dtype=torch.float32, device=coords.device)
        iou = torch.empty((b, k), dtype=torch.float32, device=coords.device)
        feeds = dict(zip(self.embedding_names, embeddings))
        feeds.update(point_coords=coords.float().contiguous(), point_labels=labels.float().contiguous())
        self._run_bound(self.decoder, feeds, {"low_res_logits": logits, "iou_predictions": iou})
        return [logits, iou]

    @staticmethod
    def _run_bound(session, inputs: dict, outputs: dict) -> None:
        binding = session.io_binding()
        for name, t in list(inputs.items()) + list(outputs.items()):
            t_ = t.contiguous()
            kind = "cuda" if t_.is_cuda else "cpu"
            bind = binding.bind_input if name in inputs else binding.bind_output
            bind(name, kind, t_.device.index or 0, np.float32, tuple(t_.shape), t_.data_ptr())
            if name in inputs:
                inputs[name] = t_  # keep the contiguous copy alive until the run ends
        if any(t.is_cuda for t in inputs.values()):
            import torch

            torch.cuda.synchronize()  # torch's kernels that wrote the inputs run on torch's stream
        session.run_with_iobinding(binding)
        binding.synchronize_outputs()


def _static_shape(node) -> tuple[int, ...]:
    return tuple(int(d) for d in node.shape)


def load_model_dir(path: str | Path, provider: str = "auto", threads: int | None = None,
                   verify: bool = True) -> SamModel:
    """Open a model directory: check model.json and the files' sha256, start onnxruntime sessions.

    Raises InputError(file, "missing" | "checksum mismatch (...)") and InputError(model.json, "unknown
    variant 'x'"). `threads`: onnxruntime intra-op threads (None: its default, one per core).
    """
    import onnxruntime as ort

    path = Path(path)
    meta = read_model_json(path)
    for name in ("encoder.onnx", "decoder.onnx"):
        if name not in meta["checksums"]:
            raise InputError(path / MODEL_JSON, f"checksums do not list {name}")
    if verify:
        verify_files(path, meta)
    providers = select_providers(provider)

    def session(name):
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.enable_cpu_mem_arena = False
        if threads:
            opts.intra_op_num_threads, opts.inter_op_num_threads = int(threads), 1
        try:
            sess = ort.InferenceSession(str(path / name), sess_options=opts, providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types for bad models
            raise InputError(path / name, f"onnxruntime cannot load it ({str(e).splitlines()[0]})") from None
        # a GPU provider that fails to start (CUDA / cuDNN libraries missing) is only logged by onnxruntime,
        # which then runs on the CPU
        got = sess.get_providers()[0]
        if got != providers[0]:
            what = (f"onnxruntime could not start {providers[0]} (its log above says why: often CUDA or cuDNN "
                    f"libraries it cannot find) and would run on {got}")
            if provider != "auto":
                raise InputError(path / name, what)
            warnings.warn(SegprepWarning(f"{path / name}: {what}; running there"), stacklevel=3)
        return sess

    # no CPU arena: it keeps a run's largest allocations for good, and with memory patterns doubles them from the
    # second run on (decoder, B = 64: 3.3 GB instead of 1.2 GB peak; an HQ ViT-B encoder: 6.7 GiB resident
    # after the second image instead of 1.0, an HQ ViT-H 11.2 instead of 3.3)
    encoder, decoder = session("encoder.onnx"), session("decoder.onnx")
    check_interface(path, meta, encoder, decoder)
    return SamModel(path, meta, encoder, decoder)


def check_interface(path: Path, meta: dict, encoder, decoder) -> None:
    """The ONNX models are what model.json says: their input / output names, the HQ decoder's extra input, the
    encoder's input size (preprocessing.target_length) and the decoder's masks per prompt. model.json has no
    checksum of its own, so an edit to it (or a model file from another export) is caught here, not mid-job."""
    def names(ios):
        return [x.name for x in ios]

    for name, sess in (("encoder", encoder), ("decoder", decoder)):
        for side, have in (("inputs", names(sess.get_inputs())), ("outputs", names(sess.get_outputs()))):
            want = meta[name].get(side)
            if want is not None and list(want) != have:
                raise InputError(path / f"{name}.onnx", f"has {side} {have}, model.json says {list(want)}")
    hq = "interm_embeddings" in names(decoder.get_inputs())
    if hq != (meta["variant"] == "hq"):
        raise InputError(path / "decoder.onnx", f"is {'an HQ-SAM' if hq else 'a SAM'} decoder, model.json says variant "
                                                f"{meta['variant']!r}")
    size = encoder.get_inputs()[0].shape[-1]
    if isinstance(size, int) and size != meta["preprocessing"]["target_length"]:
        raise InputError(path / MODEL_JSON, f"preprocessing.target_length {meta['preprocessing']['target_length']} "
                                            f"is not encoder.onnx's input size {size}")
    embedding = dict((o.name, o.shape) for o in encoder.get_outputs()).get("image_embeddings")
    low_res = meta["decoder"]["low_res_size"]  # read on a GPU only (decode_torch): checked here for every run
    if embedding and isinstance(embedding[-1], int) and low_res != 4 * embedding[-1]:  # SAM's decoder upscales 4x
        raise InputError(path / MODEL_JSON, f"decoder.low_res_size {low_res} is not 4 x encoder.onnx's embedding size "
                                            f"{embedding[-1]}")
    per_prompt = decoder.get_outputs()[names(decoder.get_outputs()).index("iou_predictions")].shape[-1] \
        if "iou_predictions" in names(decoder.get_outputs()) else None
    if isinstance(per_prompt, int) and per_prompt != meta["decoder"]["masks_per_prompt"]:
        raise InputError(path / MODEL_JSON, f"decoder.masks_per_prompt {meta['decoder']['masks_per_prompt']} is not "
                                            f"decoder.onnx's {per_prompt}")
