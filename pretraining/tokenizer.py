"""CLIP's BPE written as a Hugging Face ``tokenizer/`` folder (vocab.json, merges.txt), from the vocabulary
open_clip ships, so shipped SD-layout folders load through ``CLIPTokenizer.from_pretrained`` like real ones.
The ids equal open_clip's ``SimpleTokenizer`` (tests check it on every corpus caption)."""
from __future__ import annotations

import gzip
import json
from pathlib import Path

from bench.io import write_json, write_text


def write_tokenizer(folder: Path) -> None:
    from open_clip.tokenizer import bytes_to_unicode, default_bpe

    merges = gzip.open(default_bpe()).read().decode("utf-8").split("\n")[1:49152 - 256 - 2 + 1]
    vocab = list(bytes_to_unicode().values())
    vocab = vocab + [v + "</w>" for v in vocab] + ["".join(m.split()) for m in merges]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    folder = Path(folder)
    write_text(folder / "vocab.json", json.dumps({v: i for i, v in enumerate(vocab)}, ensure_ascii=False))
    write_text(folder / "merges.txt", "#version: 0.2\n" + "\n".join(merges) + "\n")
    write_json(folder / "tokenizer_config.json", {
        "tokenizer_class": "CLIPTokenizer", "model_max_length": 77, "do_lower_case": True,
        "bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>", "pad_token": "<|endoftext|>",
        "unk_token": "<|endoftext|>"})
    write_json(folder / "special_tokens_map.json", {
        "bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>", "pad_token": "<|endoftext|>",
        "unk_token": "<|endoftext|>"})
