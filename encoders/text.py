"""The CLIP ViT-L/14 text encoder that conditions SD 1.5, opened up to take input *embeddings*.

transformers 5's ``CLIPTextModel.forward`` takes token ids only; learnable prompts (CoOp, ORCA) must enter
as embedding rows.  ``encode_embeddings`` runs the model's own modules in its own order (token rows +
position embeddings -> causal transformer -> final layer norm), so ids and embeddings give identical outputs.

Tokenization uses CLIP's BPE.  With real weights the tokenizer comes from the weights folder
(``tokenizer/``); the tiny profile uses the same BPE vocabulary shipped inside open_clip, padding with
``<|endoftext|>`` as SD 1.5's tokenizer does.
"""
from __future__ import annotations

import functools

from pathlib import Path

import torch
from torch import nn

MAX_LENGTH = 77
BOS_ID = 49406
EOS_ID = 49407
VOCAB_SIZE = 49408


class OpenClipBPE:
    """CLIP's BPE tokenizer from open_clip's bundled vocabulary (no download)."""

    def __init__(self):
        from open_clip.tokenizer import SimpleTokenizer

        self._tok = SimpleTokenizer()

    def words(self, text: str) -> list[int]:
        return self._tok.encode(text)

    def decode(self, ids: list[int]) -> str:
        return self._tok.decode(ids)


@functools.lru_cache(maxsize=1)
def shared_open_clip_bpe() -> OpenClipBPE:
    """One per process: building the BPE reads open_clip's vocabulary (seconds on first import)."""
    return OpenClipBPE()


class HFClipBPE:
    """The tokenizer saved beside the SD weights (``tokenizer/`` of a Hugging Face layout)."""

    def __init__(self, folder: Path):
        from transformers import CLIPTokenizer

        self._tok = CLIPTokenizer.from_pretrained(str(folder))

    def words(self, text: str) -> list[int]:
        return self._tok(text, add_special_tokens=False)["input_ids"]

    def decode(self, ids: list[int]) -> str:
        return self._tok.decode(ids)


class ClipTextEncoder(nn.Module):
    """Frozen CLIP text transformer with a tokenizer; ``hidden_size`` is 768 at full size."""

    def __init__(self, model, bpe):
        super().__init__()
        # A frozen feature extractor computes no loss, and ``CLIPTextModel``'s class name maps to none of
        # transformers' losses (its ``loss_type`` is None).  Reading ``loss_function`` then warns
        # "`loss_type=None` was set in the config but it is unrecognized", and TorchScript reads every
        # attribute of the modules it traces (the SD stages hold this encoder).  Say there is no loss.
        model.loss_function = None
        self.model = model  # transformers.CLIPTextModel
        self.bpe = bpe
        self.hidden_size = int(model.config.hidden_size)
        self.max_length = MAX_LENGTH

    # -- tokens ---------------------------------------------------------------------------------------
    def word_ids(self, text: str) -> list[int]:
        """BPE ids of ``text`` without bos/eos."""
        return list(self.bpe.words(text)) if text else []

    def token_ids(self, text: str) -> torch.Tensor:
        """(77,) ids: bos, the words (truncated), eos, then eos as padding (SD 1.5's tokenizer)."""
        words = self.word_ids(text)[: self.max_length - 2]
        ids = [BOS_ID, *words, EOS_ID]
        ids += [EOS_ID] * (self.max_length - len(ids))
        return torch.tensor(ids, dtype=torch.long)

    def token_labels(self, text: str) -> list[str]:
        """A readable label per position: <bos>, each word piece, <eos>, <pad>..."""
        words = self.word_ids(text)[: self.max_length - 2]
        labels = ["<bos>", *[self.bpe.decode([w]).strip() for w in words], "<eos>"]
        return labels + ["<pad>"] * (self.max_length - len(labels))

    def token_embeddings(self, ids: torch.Tensor) -> torch.Tensor:
        """Rows of the token-embedding table (no position embedding)."""
        return self.transformer.embeddings.token_embedding(ids.to(self.device))

    @property
    def device(self) -> torch.device:
        return self.transformer.embeddings.token_embedding.weight.device

    @property
    def transformer(self):
        # transformers 5's CLIPTextModel is the text transformer itself; older versions wrap it.
        return getattr(self.model, "text_model", self.model)

    # -- encoding -------------------------------------------------------------------------------------
    def encode_embeddings(self, inputs_embeds: torch.Tensor) -> torch.Tensor:
        """(B, 77, D) token rows -> last hidden state (B, 77, D): the U-Net's ``encoder_hidden_states``."""
        from transformers.masking_utils import create_causal_mask

        tm = self.transformer
        hidden = tm.embeddings(inputs_embeds=inputs_embeds)
        mask = create_causal_mask(config=tm.config, inputs_embeds=hidden, attention_mask=None, cache=None)
        out = tm.encoder(inputs_embeds=hidden, attention_mask=mask, is_causal=True)
        return tm.final_layer_norm(out.last_hidden_state)

    def encode_ids(self, ids: torch.Tensor) -> torch.Tensor:
        if ids.dim() == 1:
            ids = ids[None]
        return self.encode_embeddings(self.token_embeddings(ids))

    def encode_text(self, text: str) -> torch.Tensor:
        """(1, 77, D) context for a fixed prompt."""
        return self.encode_ids(self.token_ids(text))


def tiny_text_config(hidden: int = 64, layers: int = 2, heads: int = 2):
    from transformers import CLIPTextConfig

    return CLIPTextConfig(
        vocab_size=VOCAB_SIZE, hidden_size=hidden, intermediate_size=hidden * 4, num_hidden_layers=layers,
        num_attention_heads=heads, max_position_embeddings=MAX_LENGTH, hidden_act="quick_gelu",
        bos_token_id=BOS_ID, eos_token_id=EOS_ID, pad_token_id=EOS_ID,
    )


def build_text_encoder(folder: Path | None, seed: int = 0, hidden: int = 64) -> ClipTextEncoder:
    """From an SD 1.5 folder (``text_encoder/`` + ``tokenizer/``), or tiny with seeded random weights."""
    from transformers import CLIPTextModel

    if folder is None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = CLIPTextModel(tiny_text_config(hidden=hidden))
        bpe = OpenClipBPE()
    else:
        # Computed in fp32 whatever the file holds (SD's fp16 variants, the small weights' fp16 text towers).
        model = CLIPTextModel.from_pretrained(str(folder / "text_encoder"), use_safetensors=None).float()
        bpe = HFClipBPE(folder / "tokenizer")
    model.eval().requires_grad_(False)
    return ClipTextEncoder(model, bpe)
