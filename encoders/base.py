"""The encoder contract.

An encoder turns frames into dense feature maps ``(B, C, h, w)`` (or, for the state oracle, vectors
``(B, D)``).  It is split at the boundary of what is frozen upstream so the runner can cache it:

    prepare(frames)            -> per-frame tensor that never changes (VAE latents, normalised pixels)
    features(prepared, context) -> feature maps; ``context`` is the condition's (B, 77, D) for SD

With a static condition (or no context at all) the runner caches ``features`` too.

Building is one template, ``EncoderConfig.build`` (validate, seed, pick the weights, wrap, freeze); an
encoder fills in its hooks only (``build_tiny``, ``build_random_full``, ``load_full``, ``wrap``).
"""
from __future__ import annotations

import abc
import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from bench.errors import UserError

MODEL_SIZES = ("tiny", "full")


@dataclass(frozen=True)
class EncoderConfig:
    name: str
    #: Where real weights come from: a local folder (Hugging Face layout), a checkpoint file, or a hub id
    #: looked up in the offline HF cache.  Empty: the env var ``ORCA_WEIGHTS_<NAME>`` then the default id.
    weights: str = ""
    #: Row label in tables and the paper's "Backbone" column.
    backbone: ClassVar[str] = ""
    #: Whether ``features`` takes a condition's context (SD does).
    takes_context: ClassVar[bool] = False
    #: Whether the built encoder has a U-Net whose cross-attention ``bench attention`` captures (SD 1.5).
    unet_cross_attention: ClassVar[bool] = False
    #: False for encoders that read the low-dimensional simulator state instead of frames.
    uses_pixels: ClassVar[bool] = True
    #: False for encoders trained with the policy (the tabula-rasa CNN): ``build`` leaves them trainable.
    frozen: ClassVar[bool] = True

    def build(self, model_size: str, seed: int = 0) -> "Encoder":
        """``model_size`` "tiny": the same classes from small configs with weights seeded by ``seed``;
        "full": the published architecture with real weights (``UserError`` naming the files if missing),
        or with weights seeded by ``seed`` where ``weights=random`` (``encoders._common.wants_random``).

        The template every encoder shares, in order: check ``model_size`` and the config (``validate``),
        pick the weights (``pick_weights``: the seeded ``build_tiny`` / ``build_random_full``, or
        ``load_full``), ``wrap`` them in the Encoder, freeze it (eval, no gradients) unless trainable."""
        if model_size not in MODEL_SIZES:
            raise UserError(f"unknown model_size {model_size!r}", "use 'tiny' or 'full'")
        self.validate()
        parts, weights_id = self.pick_weights(model_size, seed)
        encoder = self.wrap(parts, weights_id)
        return freeze(encoder) if self.frozen else encoder

    def validate(self) -> None:
        """UserError for a setting ``build`` cannot use; run when a run is resolved and again at build.
        Subclasses add their own checks after ``super().validate()``."""
        where = f"encoder {self.name!r}"
        size = getattr(self, "image_size", None)
        if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 0 or size % 8):
            raise UserError(f"{where}: image_size={size!r}", "give 0 (the frames as rendered) or a positive multiple "
                                                             "of 8 (the VAE's downsampling), e.g. 64")
        if getattr(self, "noise_seed", None) is not None:
            from bench.profiles import check_seed

            check_seed(self.noise_seed, f"{where}: noise_seed")
        for key in ("resize", "crop"):  # 0: keep the size / skip the crop (encoders._common.pixels)
            value = getattr(self, key, None)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
                raise UserError(f"{where}: {key}={value!r}", f"give 0 or a side in pixels, e.g. {key}=224")

    def pick_weights(self, model_size: str, seed: int) -> tuple[Any, str]:
        """-> (parts for ``wrap``, weights id).  Random weights are drawn under ``seeded(seed)`` and named
        "tiny-seed<n>" / "random-full-seed<n>"; loaded ones are named by ``load_full`` (their source).
        Loading is not seeded: it reads the caller's RNG as it always has."""
        from encoders._common import wants_random

        if model_size == "tiny" or wants_random(self):
            tiny = model_size == "tiny"
            with seeded(seed):
                parts = self.build_tiny(seed) if tiny else self.build_random_full(seed)
            return parts, f"{'tiny' if tiny else 'random-full'}-seed{seed}"
        return self.load_full()

    # -- hooks of the template (``seed`` is already set; a hook needs it only to reseed a part of its own) --
    def build_tiny(self, seed: int) -> Any:
        """The same classes from small configs; random weights from torch's (seeded) RNG."""
        raise NotImplementedError(f"{type(self).__name__} defines no build_tiny")

    def build_random_full(self, seed: int) -> Any:
        """The published architecture with random weights from torch's (seeded) RNG; nothing read."""
        raise NotImplementedError(f"{type(self).__name__} defines no build_random_full")

    def load_full(self) -> tuple[Any, str]:
        """-> (parts, weights id): the published architecture with weights read from disk, located and
        card-checked (``encoders._common.locate_*``); UserError naming the files and the fix if missing."""
        raise NotImplementedError(f"{type(self).__name__} defines no load_full")

    def wrap(self, parts: Any, weights_id: str) -> "Encoder":
        """The Encoder around what a hook built."""
        raise NotImplementedError(f"{type(self).__name__} defines no wrap")

    def contract_gaps(self) -> list[str]:
        """The hooks ``build``'s template needs and this class lacks (``bench.registry.contract_gaps`` asks at
        registration): none when it writes its own ``build``, else ``wrap`` and a weight builder."""
        cls = type(self)
        if cls.build is not EncoderConfig.build:
            return []
        gaps = ["wrap"] if cls.wrap is EncoderConfig.wrap else []
        builders = ("build_tiny", "build_random_full", "load_full", "pick_weights")  # one is enough (a full-only one)
        if all(getattr(cls, b) is getattr(EncoderConfig, b) for b in builders):
            gaps.append("build_tiny")
        return gaps

    def weights_env_var(self) -> str:
        return "ORCA_WEIGHTS_" + self.name.upper().replace("-", "_").replace(".", "_")

    def weights_setting(self) -> str:
        return repo_relative(self.weights or os.environ.get(self.weights_env_var(), ""))

    def weights_report(self) -> dict[str, Any]:
        """Where this encoder looks for real weights and whether they are there (``bench weights``)."""
        return {"encoder": self.name, "looks_in": self.weights_setting() or "(no weights needed)", "found": True}

    def cache_key(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["class"] = type(self).__name__
        return d


class Encoder(nn.Module):
    """A frozen visual encoder (all of its parameters are frozen unless a method fine-tunes it); frozen
    by ``EncoderConfig.build`` (one constructed directly, as for a meta-device count, is not)."""

    #: True when ``prepare`` is a costly frozen model (SD's VAE): its output is cached on disk once per
    #: frame and shared by every method on this encoder, static conditions included.
    caches_prepared: bool = False

    def __init__(self, config: EncoderConfig):
        super().__init__()
        self.config = config

    @property
    def takes_context(self) -> bool:
        return type(self.config).takes_context

    # SD-based encoders also expose ``text``: the CLIP text encoder conditions use
    # (``encoders.text.ClipTextEncoder``).  No class-level default: it would shadow an nn.Module submodule.

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 frames (B, H, W, 3) -> the frozen per-frame input of ``features`` (cached on disk)."""
        return frames.permute(0, 3, 1, 2).float().div(255.0)

    @abc.abstractmethod
    def features(self, prepared: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """-> (B, C, h, w) feature maps (or (B, D) vectors for non-pixel encoders)."""

    def forward(self, frames: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        return self.features(self.prepare(frames), context)

    def weights_id(self) -> str:
        """Identifies the weights for cache keys: "tiny-seed<n>" for tiny random weights, else the source; for
        weights with a model card (``bench pretrain``) also the card's digest, so retrained weights never
        serve features cached from the old ones."""
        wid = getattr(self, "_weights_id", "unknown")
        from pretraining.weights import card_digest

        digest = card_digest(wid.split(":")[0])
        return f"{wid}@card:{digest}" if digest else wid


def repo_relative(setting: str) -> str:
    """A relative weights path that does not exist from the working directory but does under the repository
    (``weights/sd15-small``, as profiles name shipped weights) -> that absolute path; else unchanged.  Configs
    and records keep the relative form, so they are the same on every clone."""
    if setting and not os.path.isabs(setting) and not Path(setting).expanduser().exists():
        from bench.provenance import REPO_ROOT

        if (REPO_ROOT / setting).exists():
            return str(REPO_ROOT / setting)
    return setting


def resolve_weights_folder(config: EncoderConfig, default_hub_id: str, expected: list[str]) -> Path:
    """A local folder, or a hub id found in the offline Hugging Face cache; else a UserError naming files."""
    setting = config.weights_setting() or default_hub_id
    path = Path(setting).expanduser()
    if path.exists():
        missing = [f for f in expected if not (path / f).exists()]
        if missing:
            raise UserError(
                f"weights folder {str(path)!r} for encoder {config.name!r} lacks {', '.join(missing)}",
                f"put the Hugging Face layout there ({', '.join(expected)})",
            )
        return path
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(setting, local_files_only=True))
    except Exception:  # noqa: BLE001 - not in the cache, or not a hub id
        pass
    raise UserError(
        f"no weights for encoder {config.name!r}: {setting!r} is neither a local folder nor in the offline HF cache",
        pretrain_fix(path) or f"download {default_hub_id} (files {', '.join(expected)}) and set "
        f"{config.weights_env_var()}=/path/to/folder or --set encoder.weights=/path/to/folder; or use --profile tiny",
    )


def pretrain_fix(path: Path) -> str | None:
    """The fix for missing weights that ``bench pretrain`` makes (a folder named after a recipe), else None."""
    from bench.provenance import REPO_ROOT
    from bench.registry import RECIPES

    for folder in (path, path.parent):
        if folder.name in RECIPES.names():
            shipped = folder.resolve().parent == (REPO_ROOT / "weights").resolve()
            if shipped:
                return (f"make them with `bench pretrain {folder.name}` (or restore the shipped ones: "
                        f"git checkout -- weights/{folder.name})")
            return f"make them with `bench pretrain {folder.name} --out {folder.parent}`"
    return None


def resolve_weights_file(config: EncoderConfig, default_name: str) -> Path:
    """The checkpoint file set for ``config`` (or the one ``.pth``/``.pt`` file in the folder set); else a
    UserError naming what was found."""
    from encoders._common import verify_card

    setting = config.weights_setting()
    path = Path(setting).expanduser() if setting else None
    if path is not None and path.is_dir():  # a folder, as `bench pretrain NAME --out DIR` writes: its one checkpoint
        found = sorted(p for p in path.iterdir() if p.suffix in (".pth", ".pt") and p.is_file())
        if len(found) == 1:
            verify_card(found[0])
            return found[0]
        names = ", ".join(p.name for p in found)
        raise UserError(f"weights folder {str(path)!r} for encoder {config.name!r} holds "
                        + (f"several checkpoints ({names})" if found else "no .pth or .pt checkpoint"),
                        f"set the checkpoint file itself, e.g. {str(path / (found[0].name if found else default_name))}")
    if path is not None and path.is_file():
        verify_card(path)
        return path
    where = f"{str(path)!r} does not exist" if path else "no checkpoint file is set"
    raise UserError(
        f"no weights for encoder {config.name!r}: {where}",
        (path is not None and pretrain_fix(path)) or
        f"download {default_name} and set {config.weights_env_var()}=/path/to/{default_name} "
        f"or --set encoder.weights=/path/to/{default_name}; or use --profile tiny",
    )


def seeded(seed: int):
    """Context manager: build modules under a fixed torch seed without touching the caller's RNG."""
    ctx = torch.random.fork_rng(devices=[])

    class _Seeded:
        def __enter__(self):
            ctx.__enter__()
            torch.manual_seed(seed)

        def __exit__(self, *exc):
            return ctx.__exit__(*exc)

    return _Seeded()


def freeze(module: nn.Module) -> nn.Module:
    module.eval()
    module.requires_grad_(False)
    return module
