"""The loop every recipe shares: seeded batches, AdamW with warm-up and cosine decay, an EMA of the weights,
checkpoints that a killed run resumes from bit for bit, a loss log and its PNG curve.

A recipe gives ``modules`` (trained, by name), ``loss(step, generator) -> (loss, logs)`` and ``export``.
Every random draw of step ``k`` comes from a generator seeded by (seed, k), so a resumed run takes the same
batches and noise as an uninterrupted one.
"""
from __future__ import annotations

import copy
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable

import torch
from torch import nn

from bench.io import atomic_path, write_json


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step))


class Trainer:
    def __init__(self, name: str, modules: dict[str, nn.Module], steps: int, lr: float, seed: int,
                 workdir: Path, weight_decay: float = 0.05, warmup: int = 50, ema: float = 0.0,
                 ckpt_every: int = 100, log_every: int = 5, identity: dict | None = None):
        self.name, self.modules, self.steps, self.seed = name, modules, int(steps), int(seed)
        self.workdir = Path(workdir)
        self.params = [p for m in modules.values() for p in m.parameters() if p.requires_grad]
        self.opt = torch.optim.AdamW(self.params, lr=lr, weight_decay=weight_decay, betas=(0.9, 0.98))
        self.base_lr, self.warmup = lr, warmup
        self.ema_decay = ema
        self.ema = {k: copy.deepcopy(m).requires_grad_(False) for k, m in modules.items()} if ema else {}
        self.ckpt_every, self.log_every = ckpt_every, log_every
        #: What the checkpoint must have been written under to be resumed (the recipe's settings).
        self.identity = json.dumps(identity or {}, sort_keys=True, default=str)
        self.step = 0
        self.log: list[dict] = []
        self.seconds = 0.0

    # -- checkpoints -----------------------------------------------------------------------------------
    @property
    def ckpt_path(self) -> Path:
        return self.workdir / "checkpoint.pt"

    def _state(self) -> dict:
        return {"step": self.step, "seconds": self.seconds, "opt": self.opt.state_dict(),
                "modules": {k: m.state_dict() for k, m in self.modules.items()},
                "ema": {k: m.state_dict() for k, m in self.ema.items()},
                "log": json.dumps(self.log), "identity": self.identity}

    def save(self) -> None:
        with atomic_path(self.ckpt_path) as tmp:
            torch.save(self._state(), tmp)

    def resume(self) -> bool:
        if not self.ckpt_path.exists():
            return False
        try:
            state = torch.load(self.ckpt_path, map_location="cpu", weights_only=True)
            if state.get("identity", self.identity) != self.identity:
                raise ValueError("written under other recipe settings")
            for k, m in self.modules.items():
                m.load_state_dict(state["modules"][k])
            for k, m in self.ema.items():
                m.load_state_dict(state["ema"][k])
            self.opt.load_state_dict(state["opt"])
        except Exception as e:  # noqa: BLE001 - a truncated or foreign checkpoint: set aside, start over
            aside = self.ckpt_path.with_name(f"checkpoint.corrupt-{int(time.time())}.pt")
            self.ckpt_path.rename(aside)
            print(f"pretrain {self.name}: checkpoint unreadable or from other settings, moved to {aside} "
                  f"({type(e).__name__}: {str(e)[:80]}); starting over", file=sys.stderr)
            return False
        self.step, self.seconds, self.log = int(state["step"]), float(state["seconds"]), json.loads(state["log"])
        print(f"pretrain {self.name}: resuming at step {self.step}/{self.steps}", file=sys.stderr)
        return True

    # -- the loop --------------------------------------------------------------------------------------
    def lr_at(self, step: int) -> float:
        if step < self.warmup:
            return self.base_lr * (step + 1) / self.warmup
        frac = (step - self.warmup) / max(1, self.steps - self.warmup)
        return self.base_lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, frac)))

    def run(self, loss_fn: Callable[[int, torch.Generator], tuple[torch.Tensor, dict]],
            after_step: Callable[[int], None] | None = None) -> list[dict]:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.resume()
        for m in self.modules.values():
            m.train()
        t_last = time.perf_counter()
        while self.step < self.steps:
            for group in self.opt.param_groups:
                group["lr"] = self.lr_at(self.step)
            loss, logs = loss_fn(self.step, step_generator(self.seed, self.step))
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.params, 1.0)
            self.opt.step()
            if after_step is not None:
                after_step(self.step)
            self._update_ema()
            self.step += 1
            now = time.perf_counter()
            self.seconds += now - t_last
            t_last = now
            if self.step % self.log_every == 0 or self.step == self.steps:
                self.log.append({"step": self.step, "loss": float(loss.detach()), "seconds": round(self.seconds, 2),
                                 **{k: float(v) for k, v in logs.items()}})
                if self.step % (self.log_every * 5) == 0 or self.step == self.steps:
                    extra = " ".join(f"{k} {float(v):.4g}" for k, v in logs.items())
                    print(f"pretrain {self.name}: step {self.step}/{self.steps} loss {float(loss.detach()):.4g} {extra} "
                          f"({self.seconds:.0f} s)", flush=True)
            if self.step % self.ckpt_every == 0 or self.step == self.steps:
                self.save()
        for m in self.modules.values():
            m.eval()
        return self.log

    @torch.no_grad()
    def _update_ema(self) -> None:
        if not self.ema:
            return
        d = min(self.ema_decay, (1 + self.step) / (10 + self.step))
        for k, m in self.modules.items():
            for pe, p in zip(self.ema[k].parameters(), m.parameters()):
                pe.mul_(d).add_(p.detach(), alpha=1 - d)
            for be, b in zip(self.ema[k].buffers(), m.buffers()):
                be.copy_(b)

    def final(self, key: str) -> nn.Module:
        """The module to export: its EMA when the recipe keeps one."""
        return (self.ema.get(key) or self.modules[key]).eval()


def plot_losses(log: list[dict], path: Path, title: str, keys: tuple[str, ...] = ("loss",)) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    steps = [r["step"] for r in log]
    for k in keys:
        vals = [r[k] for r in log if k in r]
        if vals:
            ax.plot(steps[: len(vals)], vals, label=k, lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def write_log(log: list[dict], path: Path) -> None:
    write_json(path, log)
