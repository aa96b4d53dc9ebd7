"""Numeric precision of the frozen encoders and the learnable-condition step (``profile.precision``).

"fp32": plain float32.  "bf16": ``torch.autocast`` to bfloat16 (CPU with AMX / AVX512-BF16, and GPUs):
matmuls and convolutions run in bf16, reductions and norms stay float32 where autocast keeps them; weights
stay float32.  The policy and its optimizer always run in float32 (``autocast`` wraps only the encoder,
the condition and the textual inversion).  The choice is measured in ``benchmarks/precision.py``.
"""
from __future__ import annotations

import contextlib

import torch
from torch import nn

PRECISIONS = ("fp32", "bf16")


def device_type(where: nn.Module | torch.device | str | None) -> str:
    """"cuda" or "cpu": the type of a device (or its name), or where a module's parameters (else buffers)
    live (cpu when it has neither): what ``autocast`` takes."""
    if isinstance(where, (str, torch.device)):
        kind = torch.device(where).type
    else:
        from bench.device import module_device

        kind = module_device(where).type
    return "cuda" if kind == "cuda" else "cpu"


def autocast(precision: str, device: str | torch.device = "cpu"):
    """A context running ``precision``: nothing for fp32, bf16 autocast on ``device``'s type otherwise
    ("cuda:1" autocasts as "cuda")."""
    if precision == "fp32":
        return contextlib.nullcontext()
    if precision == "bf16":
        return torch.autocast(device_type=device_type(device), dtype=torch.bfloat16)
    raise ValueError(f"unknown precision {precision!r}: use one of {PRECISIONS}")
