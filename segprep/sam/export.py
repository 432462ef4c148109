"""Build SAM / HQ-SAM with the official packages and export a model directory (see `model_dir.py`).

`export_sam` writes encoder.onnx, decoder.onnx and model.json; it runs the ONNX graphs in onnxruntime
(CPU) and the official torch modules on the same random input and refuses the export (ExportError)
when they differ by more than `tolerance` x max(1, max |reference|). Needs torch, torchvision, onnx
and the official `segment_anything` / `segment_anything_hq` packages (extra `export`).

The exported decoder is our own thin wrapper (`DecoderForExport`) around the official prompt encoder
and mask decoder: a batch of B prompts per call, low-resolution logits out, no upsampling in the
graph. It is checked against the official modules called the way the official predictor calls them.
"""

from __future__ import annotations

import importlib
import json
import shutil
import tempfile
import warnings
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import nn

import segprep
from segprep.atomic_file import build_directory, swap_directory
from segprep.errors import InputError, file_stat
from segprep.sam.model_dir import (
    FORMAT,
    FORMAT_VERSION,
    MODEL_JSON,
    VARIANTS,
    preprocess,
    read_model_json,
    sha256_file,
    verify_files,
)

PIXEL_MEAN = [123.675, 116.28, 103.53]
PIXEL_STD = [58.395, 57.12, 57.375]
TOLERANCE = 1e-3  # max |onnx - torch| / max(1, max |torch|), fp32
EXTERNAL_DATA_BYTES = 1_500_000_000  # above this an ONNX file keeps its weights in external data (2 GB protobuf limit)

# Everything `build_model` needs, as in the official build_sam.py (vit_b/l/h share all but the encoder).
COMMON = dict(image_size=1024, patch_size=16, encoder_mlp_ratio=4.0, encoder_window_size=14,
              encoder_use_rel_pos=True, encoder_qkv_bias=True, encoder_norm_eps=1e-6, prompt_embed_dim=256,
              mask_in_chans=16, num_multimask_outputs=3, decoder_depth=2, decoder_mlp_dim=2048,
              decoder_num_heads=8, iou_head_depth=3, iou_head_hidden_dim=256)
ENCODERS = {
    "vit_b": dict(encoder_embed_dim=768, encoder_depth=12, encoder_num_heads=12, encoder_global_attn_indexes=[2, 5, 8, 11]),
    "vit_l": dict(encoder_embed_dim=1024, encoder_depth=24, encoder_num_heads=16, encoder_global_attn_indexes=[5, 11, 17, 23]),
    "vit_h": dict(encoder_embed_dim=1280, encoder_depth=32, encoder_num_heads=16, encoder_global_attn_indexes=[7, 15, 23, 31]),
    # a random model of the same architecture for tests and benchmarks: one windowed and one global block
    "tiny": dict(encoder_embed_dim=64, encoder_depth=2, encoder_num_heads=2, encoder_global_attn_indexes=[1]),
}


class ExportError(RuntimeError):
    """The exported graphs do not reproduce the torch model (a bug or an unsupported op, not bad input)."""


def architecture(model_type: str) -> dict:
    if model_type not in ENCODERS:
        raise InputError(None, f"unknown model type '{model_type}' (choose {', '.join(ENCODERS)})")
    return {**COMMON, **ENCODERS[model_type]}


def _package(variant: str):
    """The official `modeling` package of `variant` (HQ's import is noisy about timm: quiet it)."""
    if variant not in VARIANTS:
        raise InputError(None, f"unknown variant '{variant}' (choose {', '.join(VARIANTS)})")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return importlib.import_module("segment_anything.modeling" if variant == "sam" else "segment_anything_hq.modeling")


def build_model(variant: str, arch: dict) -> nn.Module:
    """The official `Sam` of `variant` ('sam': segment_anything, 'hq': segment_anything_hq), eval mode."""
    m = _package(variant)
    a = arch
    embed = a["image_size"] // a["patch_size"]
    encoder = m.ImageEncoderViT(
        depth=a["encoder_depth"], embed_dim=a["encoder_embed_dim"], img_size=a["image_size"],
        mlp_ratio=a["encoder_mlp_ratio"], norm_layer=partial(nn.LayerNorm, eps=a["encoder_norm_eps"]),
        num_heads=a["encoder_num_heads"], patch_size=a["patch_size"], qkv_bias=a["encoder_qkv_bias"],
        use_rel_pos=a["encoder_use_rel_pos"], global_attn_indexes=tuple(a["encoder_global_attn_indexes"]),
        window_size=a["encoder_window_size"], out_chans=a["prompt_embed_dim"])
    prompt = m.PromptEncoder(embed_dim=a["prompt_embed_dim"], image_embedding_size=(embed, embed),
                             input_image_size=(a["image_size"], a["image_size"]), mask_in_chans=a["mask_in_chans"])
    transformer = m.TwoWayTransformer(depth=a["decoder_depth"], embedding_dim=a["prompt_embed_dim"],
                                      mlp_dim=a["decoder_mlp_dim"], num_heads=a["decoder_num_heads"])
    kw = dict(num_multimask_outputs=a["num_multimask_outputs"], transformer=transformer,
              transformer_dim=a["prompt_embed_dim"], iou_head_depth=a["iou_head_depth"],
              iou_head_hidden_dim=a["iou_head_hidden_dim"])
    decoder = m.MaskDecoderHQ(**kw, vit_dim=a["encoder_embed_dim"]) if variant == "hq" else m.MaskDecoder(**kw)
    return m.Sam(image_encoder=encoder, prompt_encoder=prompt, mask_decoder=decoder,
                 pixel_mean=PIXEL_MEAN, pixel_std=PIXEL_STD).eval()


def build_tiny_model(variant: str, seed: int) -> tuple[nn.Module, dict]:
    """A tiny random model of the SAM architecture; the same (variant, seed) gives the same weights.

    The official init leaves the absolute and relative position embeddings at zero; they are drawn
    here too (N(0, 0.02)) so that the export check exercises every op of the graph; the decoder's
    outputs are rescaled (`_shape_random_decoder`).
    """
    arch = architecture("tiny")
    torch.manual_seed(seed)
    model = build_model(variant, arch)
    with torch.no_grad():
        for name, p in model.image_encoder.named_parameters():
            if name == "pos_embed" or "rel_pos" in name:
                p.normal_(0.0, 0.02)
        _shape_random_decoder(model)
    return model, arch


def _shape_random_decoder(model: nn.Module, logit_gain: float = 20.0) -> None:
    """Give a random decoder outputs on the scale of a trained one, in place, so that AMG's default
    thresholds mean something on a tiny model (tests, benchmarks): mask logits x `logit_gain` (random
    logits are within +-0.3, so every stability score at offset 1.0 would be 0), predicted IoU spread
    around 1 instead of 0, and one kernel for the 2 x 2 offsets of each transposed convolution (random
    kernels paint a 4-pixel checkerboard over every mask). Random masks still mostly span the image.
    """
    d = model.mask_decoder
    for conv in d.modules():
        if isinstance(conv, nn.ConvTranspose2d):
            conv.weight.copy_(2 * conv.weight.mean((2, 3), keepdim=True).expand_as(conv.weight))
    for mlp in d.output_hypernetworks_mlps:
        mlp.layers[-1].weight.mul_(logit_gain)
        mlp.layers[-1].bias.mul_(logit_gain)
    d.iou_prediction_head.layers[-1].weight.mul_(10.0)
    d.iou_prediction_head.layers[-1].bias.fill_(0.9)


HQ_ONLY_WEIGHTS = tuple(f"mask_decoder.{m}." for m in ("hf_token", "hf_mlp", "compress_vit_feat", "embedding_encoder",
                                                          "embedding_maskfeature"))


def read_state_dict(path: Path) -> dict:
    """An official .pth file's state dict (a {"model": ...} wrapper unwrapped); anything else is an InputError."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(path, "missing") from None
    except Exception as e:  # a truncated file: "... failed finding central directory"
        detail = next(iter(str(e).strip().splitlines()), "")[:160]
        raise InputError(path, f"not a PyTorch state dict ({type(e).__name__}{': ' + detail if detail else ''})") \
            from None
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict):
        raise InputError(path, "not a PyTorch state dict")
    return state


def load_checkpoint(model: nn.Module, path: Path, state: dict | None = None) -> list[str]:
    """Load an official .pth state dict (`state`: read_state_dict(path) already); a wrong variant or model type is
    an InputError. Returns unused keys."""
    state = read_state_dict(path) if state is None else state
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as e:
        detail = next((ln.strip() for ln in str(e).splitlines()[1:] if ln.strip()), str(e))
        width = getattr(state.get("image_encoder.pos_embed"), "shape", (0,))[-1]
        fits = next((f"; its image encoder is a {t}: use --model-type {t}" for t in ("vit_b", "vit_l", "vit_h")
                     if ENCODERS[t]["encoder_embed_dim"] == width != model.image_encoder.pos_embed.shape[-1]), "")
        raise InputError(path, f"does not fit this --variant/--model-type ({detail}){fits}") from None
    missing = result.missing_keys
    if missing and all(k.startswith(HQ_ONLY_WEIGHTS) for k in missing):
        raise InputError(path, f"is a plain SAM checkpoint ({len(missing)} HQ decoder weights missing, e.g. "
                               f"{missing[0]}): use --variant sam")
    if missing:
        raise InputError(path, f"does not fit this --variant/--model-type: {len(missing)} weights missing "
                               f"(e.g. {missing[0]})")
    # the HQ decoder's own weights, unused by a plain SAM: loading them into one would drop HQ silently
    hq = [k for k in result.unexpected_keys if k.startswith(HQ_ONLY_WEIGHTS)]
    if hq:
        raise InputError(path, f"is an HQ-SAM checkpoint ({len(hq)} HQ decoder weights, e.g. {hq[0]}): use --variant hq")
    return list(result.unexpected_keys)


# ---------------------------------------------------------------------------------------------- graphs

class EncoderForExport(nn.Module):
    """Preprocessed (1, 3, T, T) image -> image embeddings [, first intermediate ViT embedding (HQ)]."""

    def __init__(self, model: nn.Module, variant: str):
        super().__init__()
        self.image_encoder, self.hq = model.image_encoder, variant == "hq"

    def forward(self, image):
        if self.hq:
            embeddings, interm = self.image_encoder(image)
            return embeddings, interm[0]  # HQ's decoder reads interm_embeddings[0] only
        return self.image_encoder(image)


class DecoderForExport(nn.Module):
    """B prompts on one image -> low-res mask logits (B, K, 256, 256) and predicted IoU (B, K).

    point_coords (B, N, 2) are in the resized T-frame (not normalised), point_labels (B, N) float:
    1 foreground, 0 background, -1 padding (the automatic generator sends one point + a padding
    point (0, 0) / -1, as the official prompt encoder adds when there is no box). SAM: the three
    multimask outputs; HQ: the best SAM token by IoU plus the HQ token (multimask, hq_token_only=False).

    The official modules do the work; only `MaskDecoder.predict_masks` is restated, so that the
    image side enters the official transformer with batch 1 instead of repeated B times: the first
    block's image projections then run once per batch (every tensor op broadcasts), and the result is
    the same arithmetic.
    """

    def __init__(self, model: nn.Module, variant: str):
        super().__init__()
        self.prompt_encoder, self.mask_decoder, self.hq = model.prompt_encoder, model.mask_decoder, variant == "hq"
        self.img_size = model.image_encoder.img_size
        with torch.no_grad():
            self.register_buffer("image_pe", model.prompt_encoder.get_dense_pe())
            self.register_buffer("no_mask", model.prompt_encoder.no_mask_embed.weight.reshape(1, -1, 1, 1)
                                 .expand(1, -1, *model.prompt_encoder.image_embedding_size).clone())

    def embed_points(self, coords, labels):
        """The official `PromptEncoder._embed_points` without in-place masked writes (traceable)."""
        pe = self.prompt_encoder.pe_layer._pe_encoding((coords + 0.5) / self.img_size)
        labels = labels.unsqueeze(-1)
        pe = pe * (labels != -1) + self.prompt_encoder.not_a_point_embed.weight * (labels == -1)
        for i, point_embedding in enumerate(self.prompt_encoder.point_embeddings):
            pe = pe + point_embedding.weight * (labels == i)
        return pe

    def forward(self, image_embeddings, *rest):
        interm, (coords, labels) = (rest[0], rest[1:]) if self.hq else (None, rest)
        d = self.mask_decoder
        sparse = self.embed_points(coords, labels)
        weights = [d.iou_token.weight, d.mask_tokens.weight] + ([d.hf_token.weight] if self.hq else [])
        output_tokens = torch.cat(weights, dim=0).unsqueeze(0).expand(sparse.size(0), -1, -1)
        tokens = torch.cat((output_tokens, sparse), dim=1)
        hs, src = d.transformer(image_embeddings + self.no_mask, self.image_pe, tokens)  # src: (B, hw, c)
        b, (c, h, w) = tokens.shape[0], image_embeddings.shape[1:]
        src = src.transpose(1, 2).reshape(b, c, h, w)
        n = d.num_mask_tokens  # HQ counts its HQ token
        iou_pred = d.iou_prediction_head(hs[:, 0, :])
        tokens_out = hs[:, 1:1 + n, :]
        up = d.output_upscaling(src)
        c, h, w = up.shape[1:]
        if not self.hq:
            hyper_in = torch.stack([mlp(tokens_out[:, i, :]) for i, mlp in enumerate(d.output_hypernetworks_mlps)], 1)
            masks = (hyper_in @ up.reshape(b, c, h * w)).reshape(b, -1, h, w)
            return masks[:, 1:], iou_pred[:, 1:]  # multimask output
        hq_features = d.embedding_encoder(image_embeddings) + d.compress_vit_feat(interm.permute(0, 3, 1, 2))
        up_hq = d.embedding_maskfeature(up) + hq_features
        hyper_in = torch.stack([d.output_hypernetworks_mlps[i](tokens_out[:, i, :]) for i in range(n - 1)], 1)
        masks_sam = (hyper_in @ up.reshape(b, c, h * w)).reshape(b, -1, h, w)
        masks_hq = (d.hf_mlp(tokens_out[:, n - 1, :]).unsqueeze(1) @ up_hq.reshape(b, c, h * w)).reshape(b, 1, h, w)
        best_iou, best = torch.max(iou_pred[:, 1:n - 1], dim=1)  # the best of the multimask SAM tokens
        best_mask = torch.gather(masks_sam[:, 1:n - 1], 1, best.reshape(b, 1, 1, 1).expand(b, 1, h, w))
        return best_mask + masks_hq, best_iou.unsqueeze(1)


def official_decode(model: nn.Module, variant: str, embeddings: list[torch.Tensor], points: torch.Tensor):
    """Low-res logits and IoU for (B, 2) points exactly as the official predictor's predict_torch."""
    sparse, dense = model.prompt_encoder(points=(points[:, None, :], torch.ones(len(points), 1, dtype=torch.int)),
                                         boxes=None, masks=None)
    kw = dict(hq_token_only=False, interm_embeddings=[embeddings[1]]) if variant == "hq" else {}
    return model.mask_decoder(image_embeddings=embeddings[0], image_pe=model.prompt_encoder.get_dense_pe(),
                              sparse_prompt_embeddings=sparse, dense_prompt_embeddings=dense,
                              multimask_output=True, **kw)


def _export_onnx(module: nn.Module, args: tuple, path: Path, input_names, output_names, dynamic_axes, opset: int,
                 external_data: bool) -> list[str]:
    """torch.onnx.export (TorchScript exporter) to `path`; weights in `path`.data when external_data. -> files."""
    import onnx

    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        raw = Path(tmp) / path.name  # the exporter may scatter >2 GB models over many files: gather them
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # TracerWarnings on the official code's Python-side shape logic
            torch.onnx.export(module, args, str(raw), dynamo=False, opset_version=opset, input_names=input_names,
                              output_names=output_names, dynamic_axes=dynamic_axes, do_constant_folding=True)
        proto = onnx.load(str(raw))  # loads any external data the exporter wrote next to it
        if external_data:
            onnx.save_model(proto, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                            location=path.name + ".data", size_threshold=1024)
            shutil.copymode(path, path.with_name(path.name + ".data"))  # onnx writes it 0600: others could not load it
            return [path.name, path.name + ".data"]
        onnx.save_model(proto, str(path))
        return [path.name]


def _max_error(onnx_out, torch_out) -> tuple[float, float]:
    """(max abs error, the tolerance it must stay under) for one output."""
    ref = torch_out.detach().numpy()
    return float(np.abs(onnx_out - ref).max()), TOLERANCE * max(1.0, float(np.abs(ref).max()))


def check_export(model: nn.Module, variant: str, out: Path, seed: int = 0) -> dict:
    """Run the ONNX graphs (onnxruntime CPU) and the official torch modules on one random image and
    points; raise ExportError when an output differs by more than its tolerance. -> measured errors."""
    import onnxruntime as ort

    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8).repeat(16, 0).repeat(16, 1)  # blocky 384 x 512
    x, _ = preprocess(image, model.image_encoder.img_size, PIXEL_MEAN, PIXEL_STD)
    sessions = {n: ort.InferenceSession(str(out / n), providers=["CPUExecutionProvider"])
                for n in ("encoder.onnx", "decoder.onnx")}
    with torch.no_grad():
        ref = model.image_encoder(torch.from_numpy(x))
        ref = [ref[0], ref[1][0]] if variant == "hq" else [ref]
        got = sessions["encoder.onnx"].run(None, {"image": x})
        points = torch.from_numpy(rng.uniform(0, 512, (7, 2)).astype(np.float32))  # B = 7, not the traced B
        ref_logits, ref_iou = official_decode(model, variant, ref, points)
    coords = np.stack([points.numpy(), np.zeros_like(points.numpy())], 1)
    labels = np.tile(np.array([[1.0, -1.0]], np.float32), (len(coords), 1))
    feeds = {"image_embeddings": ref[0].numpy(), "point_coords": coords, "point_labels": labels}
    if variant == "hq":
        feeds["interm_embeddings"] = ref[1].numpy()
    logits, iou = sessions["decoder.onnx"].run(None, feeds)
    pairs = {"image_embeddings": (got[0], ref[0]), "low_res_logits": (logits, ref_logits),
             "iou_predictions": (iou, ref_iou)}
    if variant == "hq":
        pairs["interm_embeddings"] = (got[1], ref[1])
    errors, bad = {}, []
    for name, (o, r) in pairs.items():
        if o.shape != tuple(r.shape):
            raise ExportError(f"{name}: onnx shape {o.shape} != torch shape {tuple(r.shape)}")
        err, tol = _max_error(o, r)
        errors[name] = {"max_abs_error": err, "tolerance": tol}
        if not err <= tol:
            bad.append(f"{name} max |onnx - torch| = {err:.3g} > {tol:.3g}")
    if bad:
        raise ExportError("ONNX export does not reproduce the torch model: " + "; ".join(bad))
    return errors


def export_model(model: nn.Module, variant: str, model_type: str, arch: dict, out: Path, source: dict,
                 opset: int = 17, external_data: bool | None = None) -> dict:
    """Write encoder.onnx, decoder.onnx and model.json of `model` into the existing directory `out`."""
    n_bytes = 4 * sum(p.numel() for p in model.image_encoder.parameters())
    external = n_bytes > EXTERNAL_DATA_BYTES if external_data is None else bool(external_data)
    side = arch["image_size"] // arch["patch_size"]
    emb = torch.randn(1, arch["prompt_embed_dim"], side, side)
    enc_outputs = ["image_embeddings"] + (["interm_embeddings"] if variant == "hq" else [])
    files = _export_onnx(EncoderForExport(model, variant), (torch.randn(1, 3, arch["image_size"], arch["image_size"]),),
                         out / "encoder.onnx", ["image"], enc_outputs, None, opset, external)
    dec_inputs = ["image_embeddings"] + (["interm_embeddings"] if variant == "hq" else []) + ["point_coords", "point_labels"]
    dec_args = (emb,) + ((torch.randn(1, side, side, arch["encoder_embed_dim"]),) if variant == "hq" else ()) + (
        torch.rand(4, 2, 2) * arch["image_size"], torch.tensor([[1.0, -1.0]]).repeat(4, 1))
    dyn = {"point_coords": {0: "B", 1: "N"}, "point_labels": {0: "B", 1: "N"},
           "low_res_logits": {0: "B"}, "iou_predictions": {0: "B"}}
    files += _export_onnx(DecoderForExport(model, variant), dec_args, out / "decoder.onnx", dec_inputs,
                          ["low_res_logits", "iou_predictions"], dyn, opset, False)
    errors = check_export(model, variant, out)

    import onnx
    import onnxruntime

    checksums = {f: sha256_file(out / f) for f in files}
    if source.get("file") and (out / source["file"]).is_file():
        checksums[source["file"]] = source["sha256"]
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "variant": variant, "model_type": model_type,
        "architecture": arch,
        "preprocessing": {"target_length": arch["image_size"], "pixel_mean": PIXEL_MEAN, "pixel_std": PIXEL_STD,
                          "resize": "longest side to target_length, new size int(x * s + 0.5), PIL bilinear",
                          "pad": "zeros right and bottom to target_length x target_length",
                          "input": "image (1, 3, T, T) float32 = (rgb - pixel_mean) / pixel_std, padded"},
        "encoder": {"inputs": ["image"], "outputs": enc_outputs, "external_data": external},
        "decoder": {"inputs": dec_inputs, "outputs": ["low_res_logits", "iou_predictions"],
                    "masks_per_prompt": 1 if variant == "hq" else arch["num_multimask_outputs"],
                    "multimask_output": True, "hq_token_only": False if variant == "hq" else None,
                    "low_res_size": 4 * side, "mask_threshold": 0.0,
                    "prompt": "point_coords (B, N, 2) in the resized frame, point_labels (B, N): 1, 0, -1 = padding"},
        "opset": opset,
        "checksums": checksums,
        "source": source,
        "export_check": {"tolerance": f"max |onnx - torch| <= {TOLERANCE} x max(1, max |torch|)",
                         "provider": "CPUExecutionProvider", "errors": errors,
                         "max_abs_error": max(e["max_abs_error"] for e in errors.values())},
        "versions": {"segprep": segprep.__version__, "torch": torch.__version__, "onnx": onnx.__version__,
                     "onnxruntime": onnxruntime.__version__},
    }
    (out / MODEL_JSON).write_text(json.dumps(meta, indent=1) + "\n")
    return meta


def _max_opset() -> int | None:
    """The newest ONNX opset torch's exporter writes (None where torch does not say)."""
    try:
        from torch.onnx import _constants
    except ImportError:
        return None
    return getattr(_constants, "ONNX_MAX_OPSET", None)


def export_sam(out: str | Path, variant: str, model_type: str | None = None, checkpoint: str | Path | None = None,
               tiny: bool = False, seed: int = 0, opset: int = 17, overwrite: bool = False,
               external_data: bool | None = None) -> dict:
    """Build the model (official package, a checkpoint or `tiny` random weights) and write a model dir.

    The directory appears only when the export and its check succeed (written beside it, then renamed).
    `external_data`: None = ONNX external data when the encoder exceeds ~1.5 GB; True/False force it.
    """
    out = Path(out)
    _package(variant)
    if tiny == (checkpoint is not None):
        raise InputError(None, "give exactly one of --checkpoint FILE and --tiny")
    top = _max_opset()
    if top is not None and opset > top:
        raise InputError(None, f"--opset {opset}: this torch ({torch.__version__}) exports ONNX opsets up to {top}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not overwrite:
            raise InputError(out, "exists and is not empty (use --overwrite)")
        if not (out / MODEL_JSON).is_file():  # --overwrite replaces a model directory, nothing else
            raise InputError(out, f"is not a model directory (no {MODEL_JSON}); not replacing it (pick another --out, "
                                  "or remove it yourself)")
    from segprep.errors import os_error_in, write_error

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = build_directory(out)
    except OSError as e:
        raise write_error(out, e, "cannot create the model directory") from None
    try:
        if tiny:
            model, arch = build_tiny_model(variant, seed)
            model_type = "tiny"
            with open(tmp / "tiny_state_dict.pt", "wb") as f:  # a file object: a failed write is an OSError
                torch.save(model.state_dict(), f)
            (tmp / "tiny_config.json").write_text(json.dumps({"variant": variant, "seed": seed, "architecture": arch},
                                                             indent=1) + "\n")
            source = {"kind": "tiny", "seed": seed, "file": "tiny_state_dict.pt",
                      "sha256": sha256_file(tmp / "tiny_state_dict.pt")}
        else:
            if model_type is None:
                raise InputError(None, "--model-type is required with --checkpoint")
            checkpoint = Path(checkpoint)
            file_stat(checkpoint, "missing")
            arch = architecture(model_type)
            state = read_state_dict(checkpoint)  # before the model: a bad file is told at once, not after GBs
            model = build_model(variant, arch)
            unused = load_checkpoint(model, checkpoint, state)
            source = {"kind": "checkpoint", "file": checkpoint.name, "path": str(checkpoint.resolve()),
                      "sha256": sha256_file(checkpoint), "unused_keys": len(unused)}
        meta = export_model(model, variant, model_type, arch, tmp, source, opset, external_data)
        if tiny:
            meta["checksums"]["tiny_config.json"] = sha256_file(tmp / "tiny_config.json")
            (tmp / MODEL_JSON).write_text(json.dumps(meta, indent=1) + "\n")
        try:
            swap_directory(tmp, out, exclusive=not overwrite)
        except FileExistsError:
            raise InputError(out, "was filled by another process while this one exported the model, and is "
                                  "kept") from None
    except Exception as e:
        ose = os_error_in(e)  # disk full / no permission while writing: one line naming the model directory
        if ose is None or isinstance(e, InputError):
            raise
        raise write_error(out, ose, "cannot write the model directory") from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return meta


def build_official_model(model_dir: str | Path, checkpoint: str | Path | None = None) -> nn.Module:
    """The official torch model (eval) of a model directory: tiny ones from their saved weights,
    checkpoint ones from `checkpoint` (default: the path recorded at export), sha256-checked."""
    model_dir = Path(model_dir)
    meta = read_model_json(model_dir)
    verify_files(model_dir, meta)
    model = build_model(meta["variant"], meta["architecture"])
    src = meta["source"]
    if src["kind"] == "tiny":
        model.load_state_dict(torch.load(model_dir / src["file"], map_location="cpu", weights_only=True))
        return model.eval()
    path = Path(checkpoint or src["path"])
    file_stat(path, "missing")
    if sha256_file(path) != src["sha256"]:
        raise InputError(path, f"checksum mismatch (model.json says {src['sha256'][:12]}...)")
    load_checkpoint(model, path)
    return model.eval()
