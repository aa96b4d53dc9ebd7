"""Shipped weights: ``weights/<name>/`` in the layout the real loader reads, a model card, and checksums.

``card.json`` lists every file of the folder with its sha256; loaders call ``verify_folder`` before reading,
so a corrupted or missing file is one error naming the file and the command that regenerates it.
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from bench.errors import UserError
from bench.io import write_json, write_text
from bench.provenance import REPO_ROOT, git_commit, machine, package_versions

WEIGHTS_ROOT = REPO_ROOT / "weights"
CARD = "card.json"
_NOT_HASHED = {CARD, "MODEL_CARD.md"}


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def folder_files(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).rglob("*") if p.is_file() and p.name not in _NOT_HASHED)


def write_card(folder: Path, name: str, recipe: dict, log: list[dict], summary: dict, corpus: dict,
               description: str, commit: str | None = None) -> dict:
    """``commit``: the code's git commit when training started (default: now).  Read after training, it would
    end in -dirty whenever the new weights replace tracked ones."""
    folder = Path(folder)
    files = {str(p.relative_to(folder)): {"sha256": sha256(p), "bytes": p.stat().st_size} for p in folder_files(folder)}
    card = {"name": name, "description": description, "recipe": recipe, "corpus": corpus, "summary": summary,
            "final_log": log[-1] if log else {}, "files": files, "git_commit": commit or git_commit(),
            "versions": package_versions(), "machine": machine(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "regenerate": f"bench pretrain {name}"}
    write_json(folder / CARD, card)
    lines = [f"# {name}", "", description, "",
             "A small model trained on this machine on frames of the twelve tasks: a mechanism study at small "
             "scale, never the paper's web-scale model; numbers from it are not paper numbers.", "",
             f"- regenerate: `bench pretrain {name}` (seeded; resumes after a kill)",
             f"- code: git commit {card['git_commit']}",
             f"- corpus: {json.dumps(corpus)}",
             f"- recipe: `{json.dumps(recipe)}`",
             f"- summary: `{json.dumps(summary)}`",
             f"- final losses: `{json.dumps(card['final_log'])}`",
             "", "| file | bytes | sha256 |", "|---|--:|---|"]
    lines += [f"| {k} | {v['bytes']} | `{v['sha256']}` |" for k, v in files.items()]
    write_text(folder / "MODEL_CARD.md", "\n".join(lines) + "\n")
    return card


def card_folder(path: Path) -> Path | None:
    """The folder holding ``card.json`` for a weights path (the folder itself, or a file's folder)."""
    path = Path(path)
    if not path.exists():
        return None
    for cand in (path, path.parent):
        if (cand / CARD).is_file():
            return cand
    return None


def card_digest(path: str | Path) -> str | None:
    """First 12 hex digits of the sha256 of a weights path's card (it lists every file's sha256), or None."""
    folder = card_folder(Path(path)) if path else None
    return sha256(folder / CARD)[:12] if folder is not None else None


def verify_folder(path: Path) -> None:
    """UserError naming the first missing or corrupted file of a carded weights folder (no-op without card)."""
    folder = card_folder(path)
    if folder is None:
        return
    card = json.loads((folder / CARD).read_text())
    command = card.get("regenerate") or f"bench pretrain {card.get('name', folder.name)}"
    fix = f"regenerate it with `{command}` (or restore it: git checkout -- {folder})"
    for rel, meta in card.get("files", {}).items():
        p = folder / rel
        if not p.is_file():
            raise UserError(f"weights file {str(p)!r} is missing", fix)
        if sha256(p) != meta["sha256"]:
            raise UserError(f"weights file {str(p)!r} does not match its checksum in {folder / CARD}", fix)
