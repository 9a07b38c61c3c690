"""Where the network runs and in which precision: ``--device auto|cpu|cuda[:N]`` and ``--precision``.

One place decides both for training and inference. ``auto`` takes a CUDA GPU when torch sees one (under
``torchrun`` the rank's own, ``LOCAL_RANK``), the CPU otherwise. Mixed precision follows the device:
bfloat16 where it computes it natively (Ampere and later GPUs; CPUs with AMX or AVX512-BF16), float16
with a gradient scaler on older GPUs, float32 elsewhere (a CPU without native bfloat16 only emulates it,
and is slower with it than without).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re

import torch

from reloc.errors import ConfigError

DEVICE_HELP = ("where the network runs: auto (a CUDA GPU when torch sees one, else the CPU), cpu, cuda or "
               "cuda:N")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
PRECISION_HELP = ("training precision: auto (bf16 autocast where the device computes bfloat16 natively, fp16 "
                  "with a gradient scaler on a GPU that does not, else fp32), fp32, bf16 or fp16 (GPUs only)")


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AMX tiles or AVX512-BF16); elsewhere torch emulates
    it and bf16 autocast is slower than float32."""
    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # private: absent in some torch releases
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


DEVICE_NAME = r"auto|cpu|cuda(:\d+)?"


def device_name(text: str) -> str:
    """argparse type of ``--device``: a name resolve_device understands (whether the GPU is there is
    checked when it is used)."""
    if not re.fullmatch(DEVICE_NAME, text):
        raise argparse.ArgumentTypeError(f"{text!r}: expected auto, cpu, cuda or cuda:N")
    return text


def resolve_device(name: str = "auto") -> torch.device:
    """The torch device ``name`` asks for; a GPU that is not there is a ConfigError naming what is."""
    if not re.fullmatch(DEVICE_NAME, name):
        raise ConfigError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError(f"--device {name}: torch sees no CUDA GPU here (torch {torch.__version__}, "
                          f"built {'with' if torch.version.cuda else 'without'} CUDA); use --device cpu")
    index = int(name.split(":")[1]) if ":" in name else int(os.environ.get("LOCAL_RANK", 0))
    if index >= torch.cuda.device_count():
        raise ConfigError(f"--device {name}: GPU {index} asked for, torch sees {torch.cuda.device_count()}")
    return torch.device("cuda", index)


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` made concrete for ``device``: 'fp32', 'bf16' or 'fp16'."""
    if precision not in PRECISIONS:
        raise ConfigError(f"--precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    if device.type == "cpu":
        if precision == "fp16":
            raise ConfigError("--precision fp16 is for GPUs; on the CPU use bf16 or fp32")
        return ("bf16" if native_bf16() else "fp32") if precision == "auto" else precision
    if precision == "auto":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return precision


def autocast(device: torch.device | str = "cpu", precision: str = "fp32"):
    """Mixed-precision autocast on ``device`` (``precision`` bf16 or fp16), or nothing for fp32."""
    if precision == "fp32":
        return contextlib.nullcontext()
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}[precision]
    return torch.autocast(torch.device(device).type, dtype=dtype)


def grad_scaler(device: torch.device, precision: str) -> torch.amp.GradScaler | None:
    """float16 gradients underflow without loss scaling; bfloat16 and float32 need none."""
    return torch.amp.GradScaler(device.type) if precision == "fp16" else None
