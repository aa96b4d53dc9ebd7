"""What every recipe config has: its budget, seed, frame size and the recipes it needs first."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

from bench.cache import cache_root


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

    def workdir(self) -> Path:
        return cache_root() / "pretrain" / self.name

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
