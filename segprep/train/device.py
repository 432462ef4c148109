"""Where and how a run computes: the torch device (one GPU per torchrun process), the sparse-convolution
backend, autocast's dtype and torch's deterministic algorithms."""

from __future__ import annotations

import os

import torch

from segprep.errors import InputError
from segprep.train.config import TrainConfig


def resolve_device(name: str, local_rank: int = 0, world_size: int = 1) -> torch.device:
    """The torch device of `--device` (auto | cpu | cuda | cuda:N); plain cuda is this process's
    GPU (LOCAL_RANK modulo the GPU count), which also becomes the current CUDA device: spconv launches its
    kernels on the current device's stream, wherever its tensors are."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise InputError(None, f"--device {name}: not a device (auto, cpu, cuda or cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(None, "--device cuda: no CUDA device is available")
        if dev.index is None:
            dev = torch.device("cuda", local_rank % torch.cuda.device_count())
        elif world_size > 1:
            raise InputError(None, f"--device {name} under torchrun would put every process on one GPU: pass "
                                   "--device cuda (each process takes its LOCAL_RANK's GPU)")
        elif dev.index >= torch.cuda.device_count():
            raise InputError(None, f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        torch.cuda.set_device(dev)
    return dev


def use_deterministic_algorithms() -> None:
    """torch's deterministic algorithms (warn_only: an op without one warns, it does not stop a run) and cuDNN's.
    cuBLAS is deterministic only with a fixed workspace (torch.use_deterministic_algorithms' docs), which torch reads
    from CUBLAS_WORKSPACE_CONFIG once, at the first cuBLAS call: set here, before training's first matmul, unless the
    user chose one."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.deterministic = True
    torch.backends.cudnn.benchmark = False


def resolve_backend(backend: str, device: torch.device, deterministic: bool = False) -> str:
    """'auto' is spconv on CUDA when a CUDA build of it is installed, else torch (spconv's CPU build is
    wrong with several threads); with `deterministic`, torch (spconv's CUDA kernels are not covered by
    torch.use_deterministic_algorithms). InputError for spconv on CUDA without a CUDA build of it, and for spconv
    off CUDA (wrong with several threads; the CPU wheel's backward pass needs CUDA)."""
    from segprep.model.sparse import spconv_cuda_available

    if backend == "spconv" and device.type != "cuda":
        raise InputError(None, f"backend spconv runs on CUDA only (on the {device.type} its results are wrong with "
                               "several threads and its backward pass needs CUDA): use backend torch or auto")
    if backend == "spconv" and not spconv_cuda_available():
        raise InputError(None, "backend spconv on CUDA: no CUDA build of spconv is importable (install "
                               "spconv-cu12x matching your CUDA, not the CPU wheel `spconv`)")
    if backend != "auto":
        return backend
    if device.type != "cuda" or deterministic:
        return "torch"
    return "spconv" if spconv_cuda_available() else "torch"


def autocast_dtype(cfg: TrainConfig, device: torch.device, backend: str) -> torch.dtype | None:
    """auto: bf16 on GPUs with bf16 arithmetic (compute capability 8.0+: A100, H100, ...; not emulated),
    else fp16 with the gradient scaler; fp16 also with spconv, whose convolutions cast their inputs to fp16
    under any autocast (amp.custom_fwd(cast_inputs=torch.float16)): a bf16 run would train them in fp16
    without the scaler."""
    if device.type != "cuda" or cfg.amp == "off":
        return None
    if cfg.amp == "bf16" and backend == "spconv":
        raise InputError(None, "--amp bf16: spconv computes its convolutions in fp16 under autocast; use --amp "
                               "fp16 (with the gradient scaler), --amp off, or the torch backend (config backend: torch)")
    capability = torch.cuda.get_device_capability(device)
    if cfg.amp == "bf16" and capability[0] < 8:
        raise InputError(None, f"--amp bf16: {device} (compute capability {capability[0]}.{capability[1]}) has no "
                               "bf16 arithmetic (8.0+: A100, H100, ...); use --amp fp16 or auto")
    if cfg.amp == "bf16" or (cfg.amp == "auto" and capability[0] >= 8 and backend != "spconv"):
        return torch.bfloat16
    return torch.float16
