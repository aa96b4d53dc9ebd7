"""A multi-task run: one shared policy over several tasks (suites/multitask.py), Table B's multi-task column.

    members' demos -> each member's frames and frozen features (the single-task cache entries)
                   -> their union -> one encoder, one compression layer + policy, a condition per member
                   -> behaviour cloning (bench.train, unchanged) -> every evaluation runs each member task
                   -> one record: per-task metrics of every evaluation and their mean

How the policy is told the task: through the condition, as the paper's multi-task LIBERO setting ("we
jointly train all 3 tasks with a shared policy ... the visual and task prompts can be learned jointly from
multiple tasks") implies; the paper says no more, so the reading here is:

* text conditions (text-simple, text-caption): each task's own language instruction (LIBERO's BDDL text);
* ORCA: one learnable task prompt p_t per task; the visual-prompt projection is shared by all tasks (the
  prompts are "learned jointly": p_v carries the frame, p_t the task);
* CoOp: one shared learnable context before each task's own instruction (CoOp's unified context);
* conditions without task words or parameters (SCR's null prompt) and encoders without a condition (VC-1,
  SigLIP): the policy is told nothing beyond the frames, which show three different scenes.

The rule in code: every learnable part of the members' conditions is shared, except ``PER_TASK`` (ORCA's
``task_prompt``).  Member k's condition is built with seed ``run seed + MEMBER_SEED_STRIDE * k`` so the
per-task prompts start apart; member 0's (the shared parts' init) is the run seed's, as a single-task run's.

Each member's data go through ``bench.data.build_tensors`` with that member's config, so frames, features
and their cache entries are exactly the single-task runs'.  Every evaluation runs ``eval_episodes`` of each
member from the same seeded starts as its single-task runs; its ``mean`` (what ``best`` and the tables
report) is the mean over tasks of each task's mean over episodes, its ``tasks`` each task's mean.
Evaluation runs in the run's process (``eval_workers`` must be 1): a worker would rebuild one task's agent.
``bench eval --retrain`` rebuilds single-task agents only.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from bench.data import DemoTensors, build_tensors
from bench.errors import UserError
from conditions.base import Condition

#: Learnable condition attributes kept per task; every other learnable part is shared across tasks.
PER_TASK = ("task_prompt",)
MEMBER_SEED_STRIDE = 10_000


class TaskTagged:
    """A multi-task batch's per-frame condition inputs and each frame's task index.  Indexing keeps them
    together, which is all ``bench.train.batch_features`` does with ``DemoTensors.cond_inputs``."""

    def __init__(self, prepared: torch.Tensor | None, task: torch.Tensor):
        self.prepared, self.task = prepared, task

    def __getitem__(self, idx) -> "TaskTagged":
        return TaskTagged(None if self.prepared is None else self.prepared[idx], self.task[idx])

    def __len__(self) -> int:
        return int(self.task.shape[0])

    # Moved like a tensor (a batch goes to the policy's device as one piece).
    @property
    def device(self) -> torch.device:
        return self.task.device

    def to(self, device, non_blocking: bool = False) -> "TaskTagged":
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def is_pinned(self) -> bool:
        return self.task.is_pinned() and (self.prepared is None or self.prepared.is_pinned())

    def pin_memory(self) -> "TaskTagged":
        return self._map(lambda t: t.pin_memory())

    def _map(self, fn) -> "TaskTagged":
        return TaskTagged(None if self.prepared is None else fn(self.prepared), fn(self.task))


class MultiTaskCondition(Condition):
    """The members' conditions, one per task, in one module: each frame's context comes from its own task's
    condition (``TaskTagged`` inputs).  Shared parts are the same tensors in every member."""

    def __init__(self, members: list[Condition]):
        super().__init__(members[0].config)
        self.members = nn.ModuleList(members)

    def forward(self, tagged: TaskTagged, batch_size: int) -> torch.Tensor:
        out = None
        for k, cond in enumerate(self.members):
            rows = torch.nonzero(tagged.task == k).squeeze(1)
            if rows.numel() == 0:
                continue
            prepared = None if tagged.prepared is None else tagged.prepared[rows]
            ctx = cond(prepared, int(rows.numel()))
            if out is None:
                out = ctx.new_zeros((batch_size, *ctx.shape[1:]))
            out = out.index_copy(0, rows, ctx)
        return out


def share_parameters(conditions: list[Condition]) -> tuple[list[str], list[str]]:
    """Make every member use member 0's learnable parts except ``PER_TASK``; -> (shared, per-task) names."""
    first = conditions[0]
    learnable = {n.split(".")[0] for n, p in first.named_parameters() if p.requires_grad}
    shared = sorted(learnable - set(PER_TASK))
    for cond in conditions[1:]:
        for name in shared:
            setattr(cond, name, getattr(first, name))
    return shared, sorted(learnable & set(PER_TASK))


def union(parts: list[DemoTensors]) -> DemoTensors:
    """The members' tensors as one set: frames concatenated, history indices shifted to match; for the
    learnable path, condition inputs tagged with their task."""
    offsets = np.cumsum([0] + [len(p.enc_inputs) for p in parts[:-1]])
    cached = parts[0].cached_features
    cond = None
    if not cached:
        prepared = None if parts[0].cond_inputs is None else torch.cat([p.cond_inputs for p in parts])
        task = torch.cat([torch.full((len(p.enc_inputs),), k, dtype=torch.long) for k, p in enumerate(parts)])
        cond = TaskTagged(prepared, task)
    timings: dict[str, float] = {}
    for p in parts:
        for k, v in p.timings.items():
            timings[k] = round(timings.get(k, 0) + v, 2)
    return DemoTensors(torch.cat([p.enc_inputs for p in parts]), cond, torch.cat([p.proprio for p in parts]),
                       torch.cat([p.actions for p in parts]),
                       torch.cat([p.history_index + int(o) for p, o in zip(parts, offsets)]), cached, timings)


class MultiTaskEvaluator:
    """The ``bench.evaluate.Evaluator`` interface over every member task: each evaluation runs ``episodes``
    of each task with the shared encoder and policy and that task's condition; episodes carry ``task``."""

    def __init__(self, agent, members: list, conditions: list, progress: bool = False):
        self.agent, self.members, self.conditions, self.progress = agent, members, conditions, progress
        self.last_ms_per_frame = float("nan")

    def __call__(self, episodes: int, video_episodes: int = 0) -> list[dict]:
        from bench.evaluate import Evaluator
        from bench.policy import Agent

        out, ms = [], []
        # One member's simulators at a time, made for its evaluation and closed after it: kept for the
        # run, three LIBERO tasks' would hold about 6 GB (2.1 GB a batch of 5) through training.
        for sub, cond in zip(self.members, self.conditions):
            view = Agent(self.agent.encoder, cond, self.agent.policy, precision=self.agent.precision)
            with Evaluator(view, sub, None, 1, progress=self.progress) as ev:
                eps = ev(episodes, video_episodes)
            out += [{"task": sub.task.name, **e} for e in eps]
            ms.append(ev.last_ms_per_frame)
        self.last_ms_per_frame = float(np.mean(ms))
        return out

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass


def task_means(episodes: list[dict], tasks: list[str]) -> dict[str, float]:
    return {t: float(np.mean([e["metric"] for e in episodes if e["task"] == t])) for t in tasks}


def conditioning(cfg) -> str:
    """How this run's policy is told the task (recorded in the protocol)."""
    if cfg.condition is None:
        return "not told: no condition (the frames only)"
    said = {"TextCondition": "each task's own text ({source})",
            "NullCondition": "not told: the null prompt for every task (the frames only)",
            "OrcaConfig": "a learnable task prompt per task; visual-prompt projection shared",
            "CoOpConfig": "a shared learnable context before each task's own instruction"}
    default = "each task's own {name} condition, learnable parts shared except " + ", ".join(PER_TASK)
    return said.get(type(cfg.condition).__name__, default).format(**dataclasses.asdict(cfg.condition))


def execute(cfg, results_dir: str | Path = "results", progress: bool = False, video_episodes: int = 0,
            eval_workers: int | None = None) -> dict[str, Any]:
    """``bench.runner.execute`` for a multi-task config: the members' data stage, then the runner's
    ``train_and_record`` with a ``MultiTaskEvaluator``; adds per-task metrics to the record."""
    from bench.build import build_condition, build_encoder
    from bench.demo_source import run_demos
    from bench.io import stable_hash
    from bench.params import probe_input
    from bench.precision import autocast, device_type
    from bench.runner import DataStage, _base_record, _demo_frames_fn, demos_record, train_and_record
    from bench.runkey import RunKey

    workers = eval_workers if eval_workers is not None else cfg.profile.eval_workers
    if workers != 1:
        raise UserError(f"a multi-task run ({cfg.task.name}) evaluates in its own process, not {workers} workers",
                        "use --eval-workers 1 (or --set profile.eval_workers=1)")
    if video_episodes:
        raise UserError("multi-task runs write no videos", "drop --video, or record one of its tasks alone")
    t_start = time.time()
    key = RunKey.of(cfg, results_dir)
    record = _base_record(cfg, key)
    names = list(cfg.task.members)
    subs = [dataclasses.replace(cfg, task=spec) for spec in cfg.task.member_specs()]
    torch.manual_seed(cfg.seed)
    encoder = build_encoder(cfg)
    demos, conditions, parts, extras = [], [], [], {}
    for k, sub in enumerate(subs):
        d = run_demos(sub)
        extra = {"demos": d.checksum(), "image_size": cfg.profile.image_size, "precision": cfg.profile.precision}
        with autocast(cfg.profile.precision, device_type(encoder)):
            cond = build_condition(dataclasses.replace(sub, seed=cfg.seed + MEMBER_SEED_STRIDE * k), encoder,
                                   _demo_frames_fn(sub, d), extra=extra)
            part, fshape = build_tensors(sub, d, encoder, cond, progress=progress)
        demos.append(d)
        conditions.append(cond)
        parts.append(part)
        extras[sub.task.name] = extra
    shapes = {(tuple(p.enc_inputs.shape[1:]), int(p.actions.shape[1])) for p in parts}
    if len(shapes) != 1:
        raise UserError(f"{cfg.task.name}: its tasks give different (input, action) shapes: {sorted(shapes)}",
                        "combine tasks with one robot and one camera setup")
    shared, per_task = share_parameters(conditions) if conditions[0] is not None else ([], [])
    condition = MultiTaskCondition(conditions) if conditions[0] is not None else None
    record["demos"] = {"checksum": stable_hash([d.checksum() for d in demos]),
                       "count": sum(len(d.episodes) for d in demos),
                       "tasks": {n: demos_record(d) for n, d in zip(names, demos)}}
    record["protocol"]["multitask"] = {
        "tasks": names, "eval_episodes_per_task": cfg.profile.eval_episodes_for(cfg.task.suite),
        "mean": "mean over tasks of each task's mean over episodes; best over evaluations",
        "task_conditioning": conditioning(cfg), "shared_condition_parts": shared, "per_task_condition_parts": per_task,
        "member_condition_seeds": [cfg.seed + MEMBER_SEED_STRIDE * k for k in range(len(subs))],
    }
    stage = DataStage(encoder, condition, union(parts), fshape, {"tasks": extras}, probe_input(subs[0], demos[0]),
                      frame_condition=conditions[0])
    record = train_and_record(
        cfg, key, record, stage, lambda agent, action_dim: MultiTaskEvaluator(agent, subs, conditions, progress),
        t_start, progress)
    for ev in record["evaluations"]:
        ev["tasks"] = task_means(ev["episodes"], names)
    best = max(record["evaluations"], key=lambda e: e["mean"])
    record["per_task"] = {n: {"at_best": best["tasks"][n], "best": max(e["tasks"][n] for e in record["evaluations"])}
                          for n in names}
    return record
