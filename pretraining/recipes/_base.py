"""What every recipe config has: its budget, seed, frame size and the recipes it needs first."""
from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

from bench.cache import cache_root

#: The code a recipe's training runs: its own module, the trainer, the corpus, the encoders it builds or reads.
CODE_DIRS = ("pretraining", "encoders")


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """sha256 of every ``.py`` file under CODE_DIRS (paths and bytes): a resume point written by other code
    is another run's."""
    from bench.provenance import REPO_ROOT as root

    h = hashlib.sha256()
    for d in CODE_DIRS:
        for f in sorted((root / d).rglob("*.py")):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


@dataclass(frozen=True)
class RecipeConfig:
    name: str
    steps: int = 1000
    batch: int = 64
    lr: float = 1e-3
    seed: int = 0
    #: Side of the corpus frames (the small profile's image size).
    size: int = 64
    #: Learning-rate warm-up steps (then cosine decay to zero).
    warmup: int = 100
    #: Recipes whose shipped weights this one reads (sd15-small reads clip-small's text tower).
    requires: ClassVar[tuple[str, ...]] = ()
    description: ClassVar[str] = ""

    def workdir(self, out: Path) -> Path:
        """This run's resume point: one folder per (settings, pretraining code, the weights it reads from ``out``'s
        siblings), so an edited recipe, other settings or retrained teachers never resume another run's
        checkpoint (a finished one would be exported as it is), and runs of other settings keep theirs."""
        from pretraining.weights import card_digest

        key = {"recipe": self.to_dict(), "code": code_digest(),
               "requires": {d: card_digest(Path(out).parent / d) for d in self.requires}}
        digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:12]
        return cache_root() / "pretrain" / self.name / digest

    def to_dict(self) -> dict:
        return {"class": type(self).__name__, **asdict(self)}

    def run(self, out: Path, pool=None) -> dict:
        """Train (resuming a killed run) on ``pool`` (default: the corpus, pretraining.data.train_pool), write
        the weights folder ``out``; returns the card's summary.  Recipes named in ``requires`` are read from
        ``out``'s siblings."""
        raise NotImplementedError

    def pool(self, pool=None):
        from pretraining.data import train_pool

        return pool if pool is not None else train_pool(self.size)
