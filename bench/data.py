"""Demonstrations -> training tensors, computing each frozen stage once and caching it on disk.

Static path (frozen encoder, static or no condition): whole feature maps are cached per frame and
reused across epochs, seeds and methods.  Learnable path: only what is frozen upstream is cached (the
encoder's ``prepare`` output, e.g. VAE latents, and the condition's ``prepare`` output, e.g. DINOv2
features); the rest runs with gradients in every batch.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from bench.cache import DiskCache
from bench.device import device_key, feature_chunk, to_device
from bench.frames import demo_frames
from conditions.base import check_context
from suites.demos import DemoSet

CHUNK = 64


@dataclass
class DemoTensors:
    enc_inputs: torch.Tensor  # (N, ...) features (static) or encoder-prepared inputs (learnable)
    cond_inputs: torch.Tensor | None  # (N, ...) condition-prepared inputs, learnable path only
    proprio: torch.Tensor  # (N, P)
    actions: torch.Tensor  # (N, A)
    history_index: torch.Tensor  # (N, H) long: frame indices oldest-first, clamped to the episode start
    cached_features: bool
    timings: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def history_index(lengths: list[int], history: int) -> torch.Tensor:
    """Frames before an episode's start repeat its first frame (CortexBench)."""
    rows, start = [], 0
    for n in lengths:
        t = np.arange(n)
        offs = np.arange(history - 1, -1, -1)  # oldest first
        rows.append(start + np.maximum(t[:, None] - offs[None, :], 0))
        start += n
    return torch.from_numpy(np.concatenate(rows)).long()


@torch.no_grad()
def _chunked(fn, x: torch.Tensor, chunk: int = CHUNK, progress: str = "", device: str = "cpu") -> torch.Tensor:
    """``fn`` over ``x`` in chunks computed on ``device`` (chunk: ``bench.device.feature_chunk``, 64 frames
    on the CPU), the result gathered on the CPU, where the cache keeps it."""
    if device != "cpu":
        chunk = feature_chunk(device)
    idx = range(0, x.shape[0], chunk)
    if progress:
        from bench.progress import track

        idx = track(idx, progress, unit="batch")
    return torch.cat([fn(to_device(x[i:i + chunk], device)).cpu() for i in idx])


def encoder_key(cfg, encoder, probe: torch.Tensor | None = None) -> dict:
    """What an encoder's cached outputs depend on: its config, weights, architecture (every parameter's
    name and shape) and input geometry (the shape ``prepare`` gives a probe), so a changed model
    never reads another model's cache."""
    from bench.io import stable_hash

    arch = stable_hash([(k, list(v.shape)) for k, v in encoder.state_dict().items()])
    key = {"encoder": cfg.encoder.cache_key(), "weights": encoder.weights_id(), "model_size": cfg.profile.model_size,
           "architecture": arch, "finetune": cfg.method.finetune,
           "precision": cfg.profile.precision,  # bf16 autocast changes every feature (bench/precision.py)
           **device_key(cfg.profile.device)}  # CUDA kernels give other floats; CPU keys stay as they were
    if probe is not None:
        with torch.no_grad():
            key["prepared_shape"] = list(encoder.prepare(probe).shape[1:])
    return key


def prepare_key(cfg, encoder_key_: dict) -> dict:
    """The key of the encoder's ``prepare`` stage (SD: the VAE latents): the encoder key restricted to the
    config fields ``prepare`` reads (``EncoderConfig.prepare_fields``; all of them when the encoder does not
    say), so ablations of later stages (SD timestep, layers, noise) share one entry per frame."""
    fields = getattr(type(cfg.encoder), "prepare_fields", None)
    if fields is None:
        return {**encoder_key_, "stage": "encoder.prepare"}
    config = encoder_key_["encoder"]
    return {**encoder_key_, "encoder": {"class": config["class"], **{f: config[f] for f in fields}},
            "stage": "encoder.prepare"}


def frames_set_key(cfg, demos: DemoSet) -> dict:
    """The demo frames' identity: every episode's frame-cache key (states, camera, orientation, size,
    render settings, MuJoCo version; ``bench.frames.frames_key``), so features never outlive their frames."""
    from bench.frames import frames_key
    from bench.io import stable_hash

    size = cfg.profile.image_size
    return {"task": cfg.task.name, "size": size,
            "episodes": [stable_hash(frames_key(cfg.task, ep, size)) for ep in demos.episodes]}


def encoder_inputs(cfg, demos: DemoSet, frames: np.ndarray | None) -> torch.Tensor:
    if not type(cfg.encoder).uses_pixels:
        return torch.from_numpy(np.concatenate([e.obs for e in demos.episodes])).float()
    return torch.from_numpy(frames)


def condition_key(condition, probe: torch.Tensor) -> dict:
    """A condition's static key plus its architecture and the shape of what it prepares from a probe."""
    from bench.io import stable_hash

    with torch.no_grad():
        prepared = condition.prepare(probe)
    return {"static": condition.static_key(),
            "architecture": stable_hash([(k, list(v.shape)) for k, v in condition.state_dict().items()]),
            "prepared_shape": list(prepared.shape[1:]) if prepared is not None else None}


def condition_prepare_key(cfg, condition, frames_id: dict, probe: torch.Tensor) -> dict:
    """The key of a condition's ``prepare`` stage (ORCA: its visual encoder's features of each frame): the
    frames and the condition alone, never the SD encoder's settings, so ORCA's timestep and layer
    ablations share them."""
    return {"frames": frames_id, "stage": "condition.prepare", "condition": condition_key(condition, probe),
            "model_size": cfg.profile.model_size, "precision": getattr(cfg.profile, "precision", "fp32"),
            **device_key(getattr(cfg.profile, "device", "cpu"))}


def frame_features(encoder, condition, raw: torch.Tensor) -> torch.Tensor:
    """Feature maps of raw inputs (frames or states), conditioned when the encoder takes a context."""
    return frame_stages(encoder, condition, raw)[2]


def frame_stages(encoder, condition, raw: torch.Tensor) -> tuple:
    """(encoder's prepared inputs, condition's prepared inputs or None, features): what ``frame_features``
    computes, with the stages the cache keeps."""
    prepared = encoder.prepare(raw)
    cond_prepared, context = None, None
    if condition is not None:
        cond_prepared = condition.prepare(raw)
        context = condition(cond_prepared, raw.shape[0])
        check_context(condition, encoder.text, context, raw.shape[0])
    return prepared, cond_prepared, encoder.features(prepared, context)


@torch.no_grad()
def _static_features(encoder, condition, raw: torch.Tensor, cache: DiskCache, prepared_key: dict,
                     label: str = "", device: str = "cpu", prepared_like: dict | None = None) -> torch.Tensor:
    """Features of every frame for a frozen encoder and a static condition.  When the encoder caches its
    ``prepare`` stage and the condition ignores frames, the cached stage feeds ``features`` directly."""
    if not getattr(encoder, "caches_prepared", False) or (condition is not None and condition.prepare(raw[:1]) is not None):
        return _chunked(lambda x: frame_features(encoder, condition, x), raw, progress=label, device=device)
    prepared = cache.get_or_compute_tensor(prepared_key,
                                           lambda: _chunked(encoder.prepare, raw, progress=label, device=device),
                                           **(prepared_like or {"shape": (len(raw), ...)}))
    context = None
    if condition is not None:
        context = condition(None, 1)
        check_context(condition, encoder.text, context, 1)
    return _chunked(lambda p: encoder.features(p, context), prepared, progress=label, device=device)


def trains_upstream(encoder, condition) -> bool:
    """True when features cannot be cached: a learnable condition or a trainable encoder."""
    return (condition is not None and not condition.static) or any(p.requires_grad for p in encoder.parameters())


def build_tensors(cfg, demos: DemoSet, encoder, condition, progress: bool = False) -> tuple[DemoTensors, tuple]:
    """-> (tensors, shape of one frame's features)."""
    t0 = time.time()
    uses_pixels = type(cfg.encoder).uses_pixels
    frames = demo_frames(cfg.task, demos, cfg.profile.image_size, progress=progress) if uses_pixels else None
    t_frames = time.time() - t0
    raw = encoder_inputs(cfg, demos, frames)
    frames_id = frames_set_key(cfg, demos) if uses_pixels else {"demos": demos.checksum()}
    enc_key = encoder_key(cfg, encoder, raw[:1])
    base_key = {"frames": frames_id, **enc_key}
    prepared_key = {"frames": frames_id, **prepare_key(cfg, enc_key)}
    cache = DiskCache("features")
    cond_inputs = None
    label = f"features {cfg.task.name}/{cfg.method.name}" if progress else ""
    learnable = trains_upstream(encoder, condition)
    device = cfg.profile.device
    with torch.no_grad():
        prepared, cond_prepared, probe = frame_stages(encoder, condition, to_device(raw[:1], device))
    shape = tuple(probe.shape[1:])
    # What each cache entry must be, from one frame computed here (a wrong entry is set aside and recomputed).
    like = lambda t: {"shape": (len(raw), *t.shape[1:]), "dtype": t.dtype}  # noqa: E731
    if learnable:
        enc_inputs = cache.get_or_compute_tensor(
            prepared_key, lambda: _chunked(encoder.prepare, raw, progress=label, device=device), **like(prepared))
        if cond_prepared is not None:
            cond_key = condition_prepare_key(cfg, condition, frames_id, raw[:1])
            cond_inputs = cache.get_or_compute_tensor(
                cond_key, lambda: _chunked(condition.prepare, raw, progress=label, device=device), **like(cond_prepared))
    else:
        ctx_key = condition_key(condition, raw[:1]) if condition is not None else None
        enc_inputs = cache.get_or_compute_tensor(
            {**base_key, "stage": "features", "condition": ctx_key},
            lambda: _static_features(encoder, condition, raw, cache, prepared_key, label, device, like(prepared)),
            **like(probe))
    obs = np.concatenate([e.obs for e in demos.episodes])
    proprio = torch.from_numpy(obs[:, : cfg.task.proprio_dim]).float()
    actions = torch.from_numpy(np.concatenate([e.actions for e in demos.episodes])).float()
    hist = history_index([len(e) for e in demos.episodes], cfg.profile.history)
    timings = {"seconds_frames": round(t_frames, 2), "seconds_features": round(time.time() - t0 - t_frames, 2),
               "feature_cache_hits": cache.hits, "feature_cache_misses": cache.misses}
    if cache.healed:
        timings["feature_cache_healed"] = len(cache.healed)
    return DemoTensors(enc_inputs, cond_inputs, proprio, actions, hist, not learnable, timings), shape
