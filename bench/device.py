"""Where a run's models and tensors live (``profile.device``): "cpu" (every profile's default), "cuda", or
"auto" (cuda when torch finds one, else cpu).

"auto" is resolved once, when a run's config is resolved (``bench.build.resolve_run``), so a record names
the device that ran it: ``--device auto`` on a machine without CUDA *is* the default CPU run (same label,
same record), on a GPU machine it is a ``cuda`` run with its own label.  Every profile stores "cpu": a
stored "auto" would give one profile two identities, one per kind of machine.

What lives where: encoders, conditions and the policy on the device; rendering, the simulator, the demo
tensors and every cache entry on the CPU.  Frozen features are computed on the device in chunks of
``feature_chunk(device)`` frames and brought back; a training batch is gathered on the CPU and moved once
per step (pinned, non-blocking, on CUDA).  CPU numbers and cache keys are those of the code before devices
existed: ``device_key`` adds the device to a cache key only when it is not the CPU (CUDA kernels give other
floats).
"""
from __future__ import annotations

import itertools

import torch

from bench.errors import UserError

DEVICES = ("cpu", "auto", "cuda")

#: Frames per frozen-feature batch.  CPU: the chunk every cached feature was computed with (changing it
#: would change the floats of committed caches).  CUDA: larger batches fill the GPU; 128 frames of the
#: full-size SD VAE at 256 px stay near 15 GB of activations in bf16.
FEATURE_CHUNK = {"cpu": 64, "cuda": 128}


def cuda_available() -> bool:
    return torch.cuda.is_available()


def resolve_device(name: str, require: bool = True) -> str:
    """"cpu" or "cuda" for a ``profile.device`` value.  ``require``: UserError when "cuda" is asked for
    on a machine where torch finds no CUDA device (off for configs only read here, e.g. a sweep's plan
    of GPU jobs on a login node)."""
    if name not in DEVICES:
        raise UserError(f"unknown device {name!r} for profile.device", f"use one of {', '.join(DEVICES)}")
    if name == "auto":
        return "cuda" if cuda_available() else "cpu"
    if name == "cuda" and require and not cuda_available():
        raise UserError("profile.device is 'cuda' (--device cuda) but torch finds no CUDA device here "
                        f"(torch {torch.__version__}, CUDA build: {torch.version.cuda or 'no'})",
                        "run with --device cpu or --device auto, or on a machine with an NVIDIA GPU and a CUDA "
                        "build of torch")
    return name


def device_key(device: str) -> dict:
    """The part of a cache key that says where a value was computed: nothing on the CPU (every existing
    key stays as it is), ``{"device": "cuda"}`` elsewhere."""
    return {} if device == "cpu" else {"device": device}


def feature_chunk(device: str) -> int:
    return FEATURE_CHUNK.get(torch.device(device).type, FEATURE_CHUNK["cpu"])


def to_device(x: torch.Tensor, device: str | torch.device) -> torch.Tensor:
    """``x`` on ``device``: itself when already there; from the CPU to CUDA through pinned memory with a
    non-blocking copy (the caching host allocator keeps the pinned buffer alive until the copy is done)."""
    device = torch.device(device)
    if x.device == device or (device.type == x.device.type and device.index is None):
        return x
    if x.device.type == "cpu" and device.type == "cuda":
        return (x if x.is_pinned() else x.pin_memory()).to(device, non_blocking=True)
    return x.to(device)


def module_device(module: torch.nn.Module | None) -> torch.device:
    """Where ``module``'s parameters (else buffers) live; the CPU for a module with neither."""
    t = next(itertools.chain(module.parameters(), module.buffers()), None) if module is not None else None
    return t.device if t is not None else torch.device("cpu")


def place(module, device: str | torch.device):
    """``module`` on ``device``, untouched when it is already there or holds meta tensors (parameter counts
    build full-size models on the meta device, which have no data to move)."""
    if module is None:
        return None
    tensors = itertools.chain(module.parameters(), module.buffers())
    first = next(tensors, None)
    if first is None or first.is_meta or first.device == torch.device(device):
        return module
    return module.to(device)
