"""CLIP image tower (open_clip, the paper's citation for CLIP: Cherti et al., "Reproducible scaling laws").

Which model is "CLIP ViT-L/16"?  open_clip has a ``ViT-L-16`` *config* but publishes no CLIP weights for it
(``open_clip.list_pretrained()`` lists ViT-L/16 only for SigLIP); the L-sized OpenCLIP/LAION CLIP models are
all ViT-L/14.  So the default is ``ViT-L-14`` with LAION-2B weights (``laion2b_s32b_b82k``, hub id
laion/CLIP-ViT-L-14-laion2B-s32B-b82K), and ``arch`` accepts ``ViT-L-16`` for anyone holding such a
checkpoint; the record names the arch either way.

Only the vision tower is built (``open_clip.model._build_vision_tower`` from the arch's ``vision_cfg``), and
only its ``visual.*`` weights are loaded.  Dense features: the patch tokens after ``ln_post`` (before the
projection), CLS dropped, (B, 1024, 16, 16) at 224 px for ViT-L/14.  Preprocessing = open_clip's: bicubic
resize of the short side to 224, centre crop 224, CLIP mean/std.

Weights: a checkpoint file (``open_clip_pytorch_model.bin`` / ``open_clip_model.safetensors``) or a folder
that contains one (a hub snapshot).  OpenAI's TorchScript archives are refused (weights-only loading).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from bench.errors import UserError
from bench.registry import ENCODERS
from encoders._common import (TINY_INPUT, CLIP_MEAN, CLIP_STD, load_state_dict_file, load_strict, pixels, locate_file, report_from,
                              tokens_to_map, unwrap)
from encoders.base import Encoder, EncoderConfig

DEFAULT_HUB_ID = "laion/CLIP-ViT-L-14-laion2B-s32B-b82K"
CHECKPOINT_NAMES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
TINY_VISION = dict(layers=2, width=64, head_width=32, mlp_ratio=4.0, image_size=TINY_INPUT)


def folder_model_config(checkpoint: Path) -> dict | None:
    """``model_cfg`` of the ``open_clip_config.json`` beside a checkpoint (open_clip's hub folders carry one;
    so do the small pretrained weights of this project), else None."""
    import json

    path = Path(checkpoint).parent / "open_clip_config.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())["model_cfg"]
    except (ValueError, KeyError) as e:
        raise UserError(f"{str(path)!r} is not an open_clip config ({type(e).__name__}: {e})",
                        "restore the file, or remove it to use the arch setting's config") from e


def build_tower(arch: str, model_size: str, cfg: dict | None = None):
    import open_clip
    from open_clip.model import CLIPVisionCfg, _build_vision_tower

    cfg = cfg or open_clip.get_model_config(arch)
    if cfg is None:
        raise UserError(f"open_clip has no model config {arch!r}", "use e.g. ViT-L-14 or ViT-L-16")
    vision = dict(cfg["vision_cfg"])
    if model_size == "tiny":
        vision.update(TINY_VISION)
    tower = _build_vision_tower(cfg["embed_dim"] if model_size != "tiny" else 32, CLIPVisionCfg(**vision),
                                quick_gelu=bool(cfg.get("quick_gelu", False)))
    tower.output_tokens = True
    return tower


def visual_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """The image tower's tensors of an open_clip checkpoint, ``visual.`` prefix removed."""
    state = unwrap(load_state_dict_file(path))
    return {k[len("visual."):]: v for k, v in state.items() if k.startswith("visual.")}


class ClipImageEncoder(Encoder):
    def __init__(self, config: "ClipConfig", tower, weights_id: str):
        super().__init__(config)
        self.visual = tower
        self._weights_id = weights_id

    def prepare(self, frames: torch.Tensor) -> torch.Tensor:
        size = self.visual.image_size
        size = int(size[0] if isinstance(size, (tuple, list)) else size)
        return pixels(frames, size, size, CLIP_MEAN, CLIP_STD)

    def features(self, prepared: torch.Tensor, context=None) -> torch.Tensor:
        p = next(self.visual.parameters())
        _, tokens = self.visual(prepared.to(p.device, p.dtype))  # patch tokens after ln_post, no CLS
        return tokens_to_map(tokens)


@dataclass(frozen=True)
class ClipConfig(EncoderConfig):
    #: open_clip model config name (see the module docstring for why ViT-L-14).
    arch: str = "ViT-L-14"
    backbone: ClassVar[str] = "ViT-L/14"

    def locate(self) -> Path:
        return locate_file(self, DEFAULT_HUB_ID, CHECKPOINT_NAMES)

    def weights_report(self) -> dict:
        return report_from(self, self.locate, f"hub id {DEFAULT_HUB_ID} in the offline HF cache")

    def build_tiny(self, seed: int):
        return build_tower(self.arch, "tiny")

    def build_random_full(self, seed: int):
        return build_tower(self.arch, "full")

    def load_full(self):
        path = self.locate()
        tower = build_tower(self.arch, "full", folder_model_config(path))
        load_strict(tower, visual_state_dict(path), str(path), self.name)
        return tower, str(path)

    def wrap(self, tower, weights_id: str) -> ClipImageEncoder:
        return ClipImageEncoder(self, tower, weights_id)


ENCODERS.register(ClipConfig(name="clip"))
