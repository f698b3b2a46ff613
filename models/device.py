"""--device / --dtype for every entry point (bench.run, bench.tools.micro, training.train, training.distill): one parser, one
check, one synchronise. Checked before any work: a CUDA request on a machine without CUDA fails at once."""
from __future__ import annotations

import torch

DEVICES = ("cpu", "cuda")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def add_device_args(ap, what: str = "the model") -> None:
    ap.add_argument("--device", default="cpu", help=f"where {what} runs: {' | '.join(DEVICES)} (default cpu)")
    ap.add_argument("--dtype", default="float32", help=f"{what}'s dtype: {' | '.join(DTYPES)} (default float32)")


def check_device(device: str, dtype: str) -> tuple[torch.device, torch.dtype]:
    """-> (torch device, torch dtype); ValueError naming the bad value and what is valid."""
    if device not in DEVICES:
        raise ValueError(f"--device {device!r} is unknown; valid: {', '.join(DEVICES)}")
    if dtype not in DTYPES:
        raise ValueError(f"--dtype {dtype!r} is unknown; valid: {', '.join(DTYPES)}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device cuda: torch {torch.__version__} sees no CUDA device here; valid: cpu")
    return torch.device(device), DTYPES[dtype]


def sync(device) -> None:
    """Wait for queued kernels, so a wall-clock reading covers the work (CUDA launches return at once)."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def model_device(model) -> torch.device:
    return next(model.parameters()).device
