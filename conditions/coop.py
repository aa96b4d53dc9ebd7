"""CoOp (Zhou et al., 2022) for the U-Net context: learnable prefix embeddings before the task name.

The input-embedding sequence is ``[bos][V1..Vn][task-name tokens][eos][eos as padding...]``: exactly the
text-simple sequence with ``n_ctx`` learnable rows inserted after ``<bos>`` (padding shortened to keep 77).
Only the ``n_ctx x D`` rows learn (std 0.02 init, CoOp's); the fixed rows are looked up once from the frozen
token-embedding table and kept as buffers.  The context does not depend on the frame, so ``forward``
encodes one sequence and broadcasts it over the batch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from bench.errors import UserError
from bench.registry import CONDITIONS
from conditions.base import Condition, ConditionConfig, ConditionInputs
from conditions.text import TextCondition


class CoOpCondition(Condition):
    learnable_prefixes: ClassVar[tuple[str, ...]] = ("ctx",)

    def __init__(self, config: "CoOpConfig", inputs: ConditionInputs):
        super().__init__(config)
        text = inputs.text
        self.text = [text]  # a list: the frozen encoder is not a submodule (no state_dict / .to() duplication)
        n = config.n_ctx
        prompt = TextCondition(name="_", source="simple").prompt(inputs)
        ids = text.token_ids(prompt)  # bos, words, eos, eos-padding
        # Drop n padding rows (or, for a very long name, its last words) so the sequence stays 77 long,
        # and keep the final eos so the sequence always closes.
        n_words = min(len(text.word_ids(prompt)), text.max_length - 2 - n)
        suffix_ids = torch.cat([ids[1 : 1 + n_words], ids[-1:].new_full((text.max_length - 1 - n - n_words,), int(ids[-1]))])
        with torch.no_grad():
            self.register_buffer("prefix", text.token_embeddings(ids[:1]).detach().clone(), persistent=True)
            self.register_buffer("suffix", text.token_embeddings(suffix_ids).detach().clone(), persistent=True)
        g = torch.Generator().manual_seed(inputs.seed)
        self.ctx = nn.Parameter(torch.randn(n, text.hidden_size, generator=g) * config.init_std)
        words = text.token_labels(prompt)[1 : 1 + n_words]
        self._labels = ["<bos>", *[f"[V{i + 1}]" for i in range(n)], *words, "<eos>"]
        self._labels += ["<pad>"] * (text.max_length - len(self._labels))
        self.prompt = prompt

    def input_embeddings(self) -> torch.Tensor:
        """(1, 77, D) token rows fed to the text encoder."""
        return torch.cat([self.prefix, self.ctx.to(self.prefix.dtype), self.suffix], dim=0)[None]

    def forward(self, prepared, batch_size: int) -> torch.Tensor:
        return self.text[0].encode_embeddings(self.input_embeddings()).expand(batch_size, -1, -1)

    def token_labels(self) -> list[str]:
        return list(self._labels)


@dataclass(frozen=True)
class CoOpConfig(ConditionConfig):
    static: ClassVar[bool] = False
    label: ClassVar[str] = "CoOp"
    #: Learnable prefix embeddings (paper appendix: 4, "[V][V][V][V] bin picking").
    n_ctx: int = 4
    #: Init std of the prefix rows (CoOp's random init).
    init_std: float = 0.02

    def validate(self) -> None:
        from encoders.text import MAX_LENGTH

        if not 1 <= self.n_ctx <= MAX_LENGTH - 3:
            raise UserError(f"condition {self.name!r}: n_ctx={self.n_ctx}",
                            f"learn 1 to {MAX_LENGTH - 3} context rows (paper: 4), leaving room for a word, bos and eos")
        if not (self.init_std >= 0 and math.isfinite(self.init_std)):
            raise UserError(f"condition {self.name!r}: init_std={self.init_std}",
                            "use a finite, non-negative std (CoOp: 0.02)")

    def build(self, inputs: ConditionInputs) -> Condition:
        return CoOpCondition(self, inputs)


CONDITIONS.register(CoOpConfig(name="coop"))
