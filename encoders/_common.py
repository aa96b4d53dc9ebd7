"""Helpers shared by the image encoders (private module: the registry does not import it as an entry).

* ``weights="random"`` (or ``ORCA_WEIGHTS_<NAME>=random``, or the ``random_full_weights()`` context):
  build the *full-size* architecture with seeded random weights and load nothing.  For counting
  parameters and timing (``bench params``, ``bench perf``) without downloads; the weights id then reads
  ``random-full-seed<N>`` so no record can pass such features off as pretrained ones.
* ``pixels``: CortexBench's ViT preprocessing on uint8 frames (resize the short side, centre-crop,
  normalise), on tensors so it runs on the encoder's device.
* ``load_state_dict_file``: safetensors, or ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

import argparse
import contextlib
import contextvars
import hashlib
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
import torch.nn.functional as F

from bench.errors import UserError

RANDOM = "random"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
HALF = (0.5, 0.5, 0.5)

_FORCE_RANDOM: contextvars.ContextVar[bool] = contextvars.ContextVar("orca_force_random_weights", default=False)


@contextlib.contextmanager
def random_full_weights() -> Iterator[None]:
    """Within this block every "full" build of these encoders uses random weights (no files read)."""
    token = _FORCE_RANDOM.set(True)
    try:
        yield
    finally:
        _FORCE_RANDOM.reset(token)


#: Input side of tiny ViT-family models: the tiny profile's frame size, not 224 (a 224 px tiny ViT made
#: 14x14 maps that cost more in the policy than the encoder itself).  Full builds keep the published input.
TINY_INPUT = 64


def wants_random(config) -> bool:
    return _FORCE_RANDOM.get() or config.weights_setting().strip().lower() == RANDOM


def random_report(config) -> dict[str, Any] | None:
    if config.weights_setting().strip().lower() == RANDOM:
        return {"encoder": config.name, "looks_in": "random (full-size architecture, random weights: timing only)",
                "found": True}
    return None


def report_from(config, locate: Callable[[], Path], default: str) -> dict[str, Any]:
    """``weights_report`` from a locator that returns a path or raises UserError."""
    rnd = random_report(config)
    if rnd is not None:
        return rnd
    setting = config.weights_setting()
    try:
        return {"encoder": config.name, "looks_in": str(locate()), "found": True}
    except UserError as e:
        looks = setting or f"{config.weights_env_var()} unset; default {default}"
        return {"encoder": config.name, "looks_in": looks, "found": False, "problem": e.problem, "fix": e.fix}


def pixels(frames: torch.Tensor, resize: int, crop: int, mean, std, mode: str = "bicubic") -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, crop, crop): short side to ``resize``, centre crop, normalise.
    ``resize`` 0 keeps the size; ``crop`` 0 skips the crop."""
    x = frames.permute(0, 3, 1, 2).float().div(255.0)
    if resize:
        h, w = x.shape[-2:]
        s = resize / min(h, w)
        size = (max(1, round(h * s)), max(1, round(w * s)))
        if size != (h, w):
            x = F.interpolate(x, size=size, mode=mode, align_corners=False, antialias=True).clamp_(0.0, 1.0)
    if crop:
        h, w = x.shape[-2:]
        if h < crop or w < crop:
            x = F.interpolate(x, size=(max(h, crop), max(w, crop)), mode=mode, align_corners=False).clamp_(0.0, 1.0)
            h, w = x.shape[-2:]
        top, left = (h - crop) // 2, (w - crop) // 2
        x = x[..., top:top + crop, left:left + crop]
    m = torch.tensor(mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - m) / s


def tokens_to_map(tokens: torch.Tensor) -> torch.Tensor:
    """(B, N, C) patch tokens on a square grid -> (B, C, sqrt N, sqrt N)."""
    b, n, c = tokens.shape
    side = int(round(n ** 0.5))
    if side * side != n:
        raise ValueError(f"{n} patch tokens do not form a square grid")
    return tokens.transpose(1, 2).reshape(b, c, side, side)


def load_state_dict_file(path: Path) -> dict[str, torch.Tensor]:
    """A state dict from .safetensors, or from a torch pickle restricted to tensors (weights_only=True).
    MAE-style checkpoints (VC-1) also hold an ``argparse.Namespace`` of training args: allowed, nothing else."""
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - an unpickling refusal or a corrupt file
        raise UserError(f"cannot load {str(path)!r} as a weights-only checkpoint ({type(e).__name__}: {e})",
                        "use the official state-dict file (or convert it to .safetensors); "
                        "TorchScript archives and pickles with code are refused") from e
    return obj


def unwrap(state: Any, keys=("model", "state_dict", "module")) -> dict[str, torch.Tensor]:
    """The tensor dict inside a training checkpoint ({"model": ...} and the like)."""
    for k in keys:
        if isinstance(state, dict) and k in state and isinstance(state[k], dict):
            return unwrap(state[k], keys)
    return state


def load_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], source: str, name: str) -> None:
    missing, unexpected = module.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise UserError(
            f"checkpoint {source!r} does not match encoder {name!r}: missing {missing[:5]}"
            f"{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}",
            "point the setting at the checkpoint of this architecture",
        )


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def config_digest(model) -> str:
    """8 hex digits of a diffusers model's config: part of a loaded SD model's weights id (folder:digest)."""
    import hashlib
    import json

    return hashlib.sha1(json.dumps(dict(model.config), sort_keys=True, default=str).encode()).hexdigest()[:8]


def locate_folder(config, default_id: str, files: list[str], weights: list[tuple[str, ...]]) -> Path:
    """A Hugging Face layout folder (local, or ``default_id`` in the offline cache) holding ``files`` and one
    file of each alternative group in ``weights`` (.safetensors or .bin); else a UserError naming them all."""
    from encoders.base import resolve_weights_folder

    wanted = files + [" or ".join(group) for group in weights]
    try:
        folder = resolve_weights_folder(config, default_id, files)
    except UserError as e:
        raise UserError(e.problem, e.fix.replace(f"files {', '.join(files)}", f"files {'; '.join(wanted)}")
                        .replace(f"({', '.join(files)})", f"({'; '.join(wanted)})")) from None
    missing = [" or ".join(g) for g in weights if not any((folder / f).exists() for f in g)]
    if missing:
        raise UserError(f"weights folder {str(folder)!r} for encoder {config.name!r} lacks {'; '.join(missing)}",
                        f"put {default_id}'s files there: {'; '.join(wanted)}")
    verify_card(folder)
    return folder


def verify_card(path: Path) -> None:
    """Weights made by ``bench pretrain`` carry a card with every file's checksum: check them before loading."""
    from pretraining.weights import verify_folder

    verify_folder(path)


def locate_file(config, default_id: str, names: tuple[str, ...]) -> Path:
    """A checkpoint file: the setting itself, or one of ``names`` inside the setting's folder or the offline
    HF cache entry of ``default_id``; else a UserError naming the files expected."""
    setting = config.weights_setting() or default_id
    path = Path(setting).expanduser()
    if path.is_file():
        verify_card(path)
        return path
    folders = [path] if path.is_dir() else []
    if not folders:
        try:
            from huggingface_hub import snapshot_download

            folders.append(Path(snapshot_download(setting, local_files_only=True)))
        except Exception:  # noqa: BLE001 - not a hub id in the offline cache
            pass
    for folder in folders:
        for name in names:
            if (folder / name).is_file():
                verify_card(folder / name)
                return folder / name
    where = f"folder {str(path)!r} lacks {' or '.join(names)}" if folders else \
        f"{setting!r} is neither a file, a folder nor a hub id in the offline HF cache"
    raise UserError(
        f"no weights for encoder {config.name!r}: {where}",
        f"download {default_id} ({names[-1]}) and set {config.weights_env_var()}=/path/to/it "
        f"or --set encoder.weights=/path/to/it; or use --profile tiny",
    )


def _frame_seed(noise_seed: int, latent: torch.Tensor) -> int:
    h = hashlib.blake2b(latent.detach().to("cpu", torch.float32).contiguous().numpy().tobytes(), digest_size=8,
                        key=str(int(noise_seed)).encode())
    return int.from_bytes(h.digest(), "little") & ((1 << 63) - 1)


def seeded_noise(latents: torch.Tensor, mode: str, seed: int) -> torch.Tensor:
    """The deterministic eps of diffusion encoders' features (SD 1.5, SD 3): "none" zeros, "shared" one
    draw from ``seed`` for every frame, "per-frame" a draw seeded by (``seed``, the frame's latent bytes),
    so a frame gets the same noise at any batch position.  Meta tensors (``bench params``) get zeros."""
    if mode == "none" or latents.device.type == "meta":
        return torch.zeros_like(latents)
    if mode == "shared":
        g = torch.Generator().manual_seed(int(seed))
        eps = torch.randn(tuple(latents.shape[1:]), generator=g, dtype=torch.float32)
        return eps.to(latents.device, latents.dtype).expand_as(latents)
    eps = []
    for z in latents:
        g = torch.Generator().manual_seed(_frame_seed(seed, z))
        eps.append(torch.randn(z.shape, generator=g, dtype=torch.float32))
    return torch.stack(eps).to(latents.device, latents.dtype)
