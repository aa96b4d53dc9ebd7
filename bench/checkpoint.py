"""A run's checkpoints: the resume point written after every evaluation, and the final trained state.

Both are plain tensors and containers (``torch.load(weights_only=True)``), written atomically, found
through the run's ``RunKey``.  A resume point that cannot be read, or that was written under another
config (a profile or encoder default changed since), is moved aside (``<file>.corrupt-<time>`` /
``.stale-<time>``), reported in one line, and the run starts from epoch 0: it never blocks the run and is
never silently ignored.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from bench.errors import UserError
from bench.io import first_line, load_torch, save_torch, set_aside

#: What a final checkpoint must hold for ``bench eval`` / ``bench attention`` to rebuild the agent.
FINAL_KEYS = ("task", "method", "seed", "profile", "overrides", "feature_shape", "action_dim", "agent")
PARTIAL_KEYS = ("config", "epoch", "losses", "evaluations", "agent", "optimizer")


@dataclass
class Resume:
    """Where a run picks up: epoch 0 with nothing, or a resume point's state."""

    epoch: int = 0
    losses: list = field(default_factory=list)
    evaluations: list = field(default_factory=list)


def param_order(agent) -> list[str]:
    """The trainable parameters' names in the order the optimizer holds them (``bench.train``)."""
    return [n for n, p in agent.named_parameters() if p.requires_grad]


def _shapes(state: dict) -> dict:
    return {k: tuple(v.shape) for k, v in state.items()}


class Checkpointer:
    def __init__(self, key, config: dict[str, Any]):
        self.key = key
        self.config = config

    def resume(self, agent, optimizer) -> Resume:
        """Load the resume point into ``agent`` and ``optimizer`` if there is a usable one."""
        path = self.key.partial
        if not path.exists():
            return Resume()
        try:
            ck = load_torch(path)
            if not isinstance(ck, dict) or any(k not in ck for k in PARTIAL_KEYS):
                raise ValueError(f"lacks {[k for k in PARTIAL_KEYS if not isinstance(ck, dict) or k not in ck]}")
        except MemoryError:  # the machine's problem, not the file's
            raise
        except Exception as e:  # noqa: BLE001 - truncated, not a checkpoint, written by other code
            set_aside(path, "corrupt", f"is an unreadable resume point ({type(e).__name__}: {first_line(e)}); "
                                       "starting from epoch 0")
            return Resume()
        if ck["config"] != self.config:
            set_aside(path, "stale", "is a resume point written under other settings than this run's; "
                                     "starting from epoch 0")
            return Resume()
        if "param_order" in ck and ck["param_order"] != param_order(agent):
            # Optimizer state is matched to parameters by position: a new order (same shapes) would load the
            # Adam moments of one tensor into another.
            set_aside(path, "stale", "is a resume point whose trainable parameters came in another order; "
                                     "starting from epoch 0")
            return Resume()
        if _shapes(ck["agent"]) != _shapes(agent.trainable_state()):
            set_aside(path, "stale", "is a resume point of another model (its tensors do not match this run's); "
                                     "starting from epoch 0")
            return Resume()
        try:  # first: torch checks the groups before it changes anything, and the agent stays untouched
            optimizer.load_state_dict(ck["optimizer"])
        except (ValueError, KeyError, TypeError, IndexError) as e:
            set_aside(path, "stale", "is a resume point whose optimizer state does not fit this run's "
                                     f"({type(e).__name__}: {first_line(e)}); starting from epoch 0")
            return Resume()
        agent.load_trainable_state(ck["agent"])
        return Resume(int(ck["epoch"]), list(ck["losses"]), list(ck["evaluations"]))

    def save_partial(self, epoch: int, losses: list, evaluations: list, agent, optimizer) -> None:
        save_torch(self.key.partial, {"config": self.config, "epoch": epoch, "losses": losses,
                                      "evaluations": evaluations, "agent": agent.trainable_state(),
                                      "optimizer": optimizer.state_dict(), "param_order": param_order(agent)})

    def save_final(self, cfg, agent, feature_shape, action_dim: int, condition_extra: dict) -> Path:
        save_torch(self.key.checkpoint, {
            "config": self.config, "overrides": cfg.overrides(), "task": cfg.task.name, "method": cfg.method.name,
            "seed": cfg.seed, "profile": cfg.profile.name, "label": self.key.label,
            "feature_shape": list(feature_shape), "action_dim": action_dim, "condition_extra": condition_extra,
            # The run's thread count (its profile's, or its share of a sweep's cores): `bench eval` reuses it.
            "torch_threads": torch.get_num_threads(), "agent": agent.trainable_state()})
        return self.key.checkpoint

    def clear_partial(self) -> None:
        if self.key.partial.exists():
            self.key.partial.unlink()


def load_final(path: str | Path) -> dict[str, Any]:
    """A final checkpoint, checked; UserError naming the file if it cannot be read or is not one."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"no checkpoint at {str(path)!r}",
                        "give a record under results/runs or its checkpoint under results/checkpoints "
                        "(written when a run finishes)")
    try:
        ck = load_torch(path)
    except Exception as e:  # noqa: BLE001 - truncated, not a torch file, or holds objects
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        raise UserError(f"cannot read checkpoint {str(path)!r}: {type(e).__name__}: {first}",
                        "rerun the run with `bench run ... --force` to write it again") from e
    missing = [k for k in FINAL_KEYS if not isinstance(ck, dict) or k not in ck]
    if missing:
        raise UserError(f"{str(path)!r} is not a run's final checkpoint (it lacks {', '.join(missing)})",
                        "give the seed<k>.pt of a finished run, not a .partial.pt resume point")
    return ck
