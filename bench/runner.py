"""One run = (task, method, seed, profile): demos -> frozen cache -> behaviour cloning with periodic online
evaluation -> one record.

A run checkpoints after every evaluation (``results/checkpoints/...partial.pt``, ``bench.checkpoint``) and
resumes there when restarted; the record is written atomically at the end, so a killed run leaves no
partial record.  A run that fails is recorded as failed (status, error) and the caller goes on; an ok
record it replaces is kept beside it.  Every path comes from the run's ``bench.runkey.RunKey``.

Pieces: ``execute`` sets a run up and calls ``bench.train.train`` with an ``EvalSchedule`` (evaluation,
videos, tracking and the resume point after each epoch); ``Checkpointer`` reads and writes checkpoints;
``_base_record`` / ``_finish_record`` / ``_failed_record`` build the record.
"""
from __future__ import annotations

import contextlib
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from bench.build import RunConfig, build_agent, build_condition, build_encoder, resolve_run
from bench.checkpoint import Checkpointer
from bench.data import build_tensors
from bench.device import device_key
from bench.errors import UserError
from bench.evaluate import AgentSpec, Evaluator, write_video
from bench.io import check_writable_dir, set_aside
from bench.params import counted_parameters, probe_input
from bench.perf import frame_latency_ms
from bench.precision import autocast, device_type
from bench.provenance import git_commit, machine, package_versions
from bench.records import SCHEMA_VERSION, read_record, validate, write_record
from bench.runkey import RunKey, current_ok_record, profile_label, record_is_current  # noqa: F401 (re-exported)
from bench.tracking import Tracker
from bench.train import make_optimizer, train
from suites.render import RENDER_SETTINGS

__all__ = ["profile_label", "run_record_path", "checkpoint_path", "execute", "run_one", "current_ok_record",
           "record_is_current", "protocol", "torch_threads", "DataStage", "train_and_record"]


def run_record_path(results_dir: str | Path, cfg: RunConfig) -> Path:
    return RunKey.of(cfg, results_dir).record


def checkpoint_path(results_dir: str | Path, cfg: RunConfig, partial: bool = False) -> Path:
    key = RunKey.of(cfg, results_dir)
    return key.partial if partial else key.checkpoint


def protocol(cfg: RunConfig) -> dict[str, Any]:
    p, t = cfg.profile, cfg.task
    return {
        "demos": p.demos_for(t.suite), "epochs": p.epochs, "eval_every": p.eval_every,
        "eval_epochs": p.eval_epochs(), "eval_episodes": p.eval_episodes_for(t.suite), "eval_seed": p.eval_seed, "eval_batch": p.eval_batch,
        "metric_rule": t.metric_rule(), "metric": t.metric, "camera": t.camera, "orientation": t.orientation,
        "image_size": p.image_size, "history": p.history, "steps_per_epoch": p.steps_per_epoch,
        "upstream_steps_per_epoch": p.upstream_steps_per_epoch,
        "upstream_batch_size": p.upstream_batch_size or p.batch_size, "history_fusion": p.history_fusion,
        "proprio_dim": t.proprio_dim, "horizon": t.horizon, "eval_horizon": p.eval_horizon_for(t), "batch_size": p.batch_size, "lr": p.lr,
        "compression_channels": p.compression_channels, "render": RENDER_SETTINGS,
        "deterministic_actions": True, "action_clipping": True,
    }


# --- the record builder ----------------------------------------------------------------------------------
def _base_record(cfg: RunConfig, key: RunKey | None = None) -> dict[str, Any]:
    return {
        "schema": SCHEMA_VERSION, "status": "running", "best": None,
        "metric": {"name": cfg.task.metric_name(), "rule": cfg.task.metric_rule()},
        "task": cfg.task.name, "suite": cfg.task.suite, "method": cfg.method.name, "seed": cfg.seed,
        "profile": key.label if key is not None else profile_label(cfg), "profile_base": cfg.profile.name,
        "method_spec": {"encoder": cfg.method.encoder, "condition": cfg.method.condition,
                        "label": cfg.method.label, "finetune": cfg.method.finetune,
                        "backbone": type(cfg.encoder).backbone},
        "protocol": protocol(cfg), "evaluations": [], "config": cfg.to_dict(), "overrides": cfg.overrides(),
        "versions": package_versions(), "git_commit": git_commit(), "machine": machine(),
        "torch_threads": torch.get_num_threads(),
    }


def _finish_record(record: dict[str, Any], schedule: "EvalSchedule", losses: list[float], data_timings: dict,
                   t_start: float) -> dict[str, Any]:
    evaluations = schedule.evaluations
    best = max(evaluations, key=lambda e: e["mean"])
    record.update(status="ok", best=best["mean"], best_epoch=best["epoch"], last=evaluations[-1]["mean"],
                  evaluations=evaluations)
    record["train"]["loss"] = losses
    latency = schedule.latency
    record["timings"] = {**data_timings, **{k: round(v, 2) for k, v in schedule.timings.items()},
                         "seconds_total": round(time.time() - t_start, 2),
                         # Encoder + condition + policy forward per frame during evaluation (batched over
                         # the lockstep episodes; rendering and physics excluded).
                         "ms_per_frame": round(sum(latency) / len(latency), 3) if latency else None}
    if schedule.videos:
        record["videos"] = schedule.videos
    return record


def demos_record(demos) -> dict[str, Any]:
    """The record's account of a run's demonstrations."""
    return {"checksum": demos.checksum(), "count": len(demos.episodes), "seeds": [e.seed for e in demos.episodes],
            "expert": demos.meta.get("expert", {})}


def _failed_record(cfg: RunConfig, key: RunKey, e: BaseException) -> dict[str, Any]:
    record = _base_record(cfg, key)
    record.update(status="failed", error={
        "type": type(e).__name__,
        "message": e.problem + (f" -- {e.fix}" if e.fix else "") if isinstance(e, UserError) else str(e),
        "user_error": isinstance(e, UserError),
        "traceback": traceback.format_exc(limit=20),
    })
    return record


# --- the training loop: evaluation, videos, tracking and the resume point after each epoch --------------
class EvalSchedule:
    """Called after every epoch: evaluates on the profile's evaluation epochs, writes videos of the last
    one, logs, and saves the resume point (what the old closure did with five outer variables)."""

    def __init__(self, cfg: RunConfig, key: RunKey, evaluator: Evaluator, tracker: Tracker, checkpointer: Checkpointer,
                 agent, optimizer, video_episodes: int = 0, evaluations: list | None = None):
        self.cfg, self.key, self.evaluator, self.tracker = cfg, key, evaluator, tracker
        self.checkpointer, self.agent, self.optimizer = checkpointer, agent, optimizer
        self.video_episodes = video_episodes
        self.epochs = set(cfg.profile.eval_epochs())
        self.episodes = cfg.profile.eval_episodes_for(cfg.task.suite)
        self.evaluations: list[dict] = list(evaluations or [])
        self.timings = {"seconds_train": 0.0, "seconds_eval": 0.0}
        self.videos: list[str] = []
        self.latency: list[float] = []
        self._t_train = time.time()

    def __call__(self, epoch: int, losses: list[float]) -> None:
        self.tracker.log(epoch, {"train/loss": losses[-1]})
        if epoch not in self.epochs:
            return
        self.timings["seconds_train"] += time.time() - self._t_train
        t_eval = time.time()
        last = epoch == self.cfg.profile.epochs
        eps = self.evaluator(self.episodes, self.video_episodes if last else 0)
        for ep in eps:
            frames = ep.pop("_video", None)
            if frames is not None:
                self.videos.append(str(write_video(self.key.video(ep["seed"]), frames)))
        mean = float(sum(e["metric"] for e in eps) / len(eps))
        self.latency.append(self.evaluator.last_ms_per_frame)
        self.evaluations.append({"epoch": epoch, "mean": mean, "train_loss": losses[-1], "episodes": eps})
        self.tracker.log(epoch, {"eval/mean": mean})
        self.timings["seconds_eval"] += time.time() - t_eval
        if not last:
            self.checkpointer.save_partial(epoch, losses, self.evaluations, self.agent, self.optimizer)
        self._t_train = time.time()


def _train_budget(cfg: RunConfig, data) -> tuple[int, int]:
    """(steps per epoch, batch size): the profile's, or its upstream caps when features are not cached."""
    steps_per_epoch, batch_size = cfg.profile.steps_per_epoch, cfg.profile.batch_size
    if not data.cached_features:
        steps_per_epoch = cfg.profile.upstream_steps_per_epoch or steps_per_epoch
        batch_size = cfg.profile.upstream_batch_size or batch_size
    full_pass = -(-len(data) // batch_size)
    return (min(steps_per_epoch, full_pass) if steps_per_epoch else full_pass), batch_size


def execute(cfg: RunConfig, results_dir: str | Path = "results", progress: bool = False,
            video_episodes: int = 0, eval_workers: int | None = None) -> dict[str, Any]:
    """Run ``cfg`` to completion (resuming a checkpoint if one exists) and return the ok record."""
    if getattr(cfg.task, "members", None):  # one shared policy over several tasks (suites/multitask.py)
        from bench.multitask import execute as execute_multitask

        return execute_multitask(cfg, results_dir, progress, video_episodes, eval_workers)
    from bench.demo_source import run_demos

    t_start = time.time()
    key = RunKey.of(cfg, results_dir)
    record = _base_record(cfg, key)
    demos = run_demos(cfg)  # profile.demo_source: generated here, or imported CortexBench episodes
    record["demos"] = demos_record(demos)
    torch.manual_seed(cfg.seed)
    encoder = build_encoder(cfg)
    frames_fn = _demo_frames_fn(cfg, demos)
    condition_extra = {"demos": demos.checksum(), "image_size": cfg.profile.image_size,
                       "precision": cfg.profile.precision, **device_key(cfg.profile.device)}
    with autocast(cfg.profile.precision, device_type(encoder)):  # frozen features, TADP's inversion
        condition = build_condition(cfg, encoder, frames_fn, extra=condition_extra)
        data, fshape = build_tensors(cfg, demos, encoder, condition, progress=progress)

    def evaluator(agent, action_dim: int) -> Evaluator:
        spec = AgentSpec(cfg.task.name, cfg.method.name, cfg.seed, cfg.profile.name, cfg.overrides(), fshape,
                         action_dim, condition_extra)
        workers = eval_workers if eval_workers is not None else cfg.profile.eval_workers
        return Evaluator(agent, cfg, spec, workers, progress=progress)

    stage = DataStage(encoder, condition, data, fshape, condition_extra,
                      probe_input(cfg, demos, cfg.profile.device))
    return train_and_record(cfg, key, record, stage, evaluator, t_start, progress, video_episodes)


@dataclass
class DataStage:
    """What the training loop needs from a run's data stage."""

    encoder: Any
    #: The agent's condition (trained with the policy when learnable).
    condition: Any
    data: Any  # bench.data.DemoTensors
    feature_shape: tuple
    #: What the condition was fitted on (its cache key's extra part; checkpoints keep it for ``bench eval``).
    condition_extra: dict
    #: One raw input for Table F's counts and latency (``bench.params.probe_input``).
    probe: torch.Tensor
    #: The condition one frame runs through for those counts and that latency (default: ``condition``).
    frame_condition: Any = None

    def __post_init__(self):
        if self.frame_condition is None:
            self.frame_condition = self.condition


def train_and_record(cfg: RunConfig, key: RunKey, record: dict[str, Any], stage: DataStage, evaluator,
                     t_start: float, progress: bool = False, video_episodes: int = 0) -> dict[str, Any]:
    """Agent, optimizer, resume point, behaviour cloning with the evaluation schedule, final checkpoint and
    the finished record.  ``evaluator(agent, action_dim)`` makes the ``Evaluator`` (or one with its
    interface: ``__call__(episodes, video_episodes)``, ``last_ms_per_frame``, a context manager)."""
    encoder, condition, data, fshape = stage.encoder, stage.condition, stage.data, stage.feature_shape
    action_dim = int(data.actions.shape[1])
    agent = build_agent(cfg, encoder, condition, fshape, action_dim)
    optimizer = make_optimizer(agent, cfg.profile.lr)
    record["train"] = {"learnable_params": agent.learnable_parameter_groups(),
                       "frozen_params": sum(p.numel() for p in agent.parameters() if not p.requires_grad),
                       "samples": len(data), "cached_features": data.cached_features, "feature_shape": list(fshape),
                       # Table F's counts: the modules that run on a frame, text encoder excluded (bench/params.py).
                       "counted_params": counted_parameters(encoder, stage.frame_condition, stage.probe)}
    steps_per_epoch, batch_size = _train_budget(cfg, data)
    record["train"].update(steps_per_epoch=steps_per_epoch, batch_size=batch_size)

    checkpointer = Checkpointer(key, cfg.to_dict())
    resume = checkpointer.resume(agent, optimizer)
    if resume.epoch:
        record["resumed_from_epoch"] = resume.epoch
        if progress:
            print(f"resuming {cfg.task.name}/{cfg.method.name}/seed{cfg.seed} at epoch {resume.epoch}/"
                  f"{cfg.profile.epochs} ({len(resume.evaluations)} evaluations kept)", file=sys.stderr, flush=True)
    tracker = Tracker(cfg.logging, key.name, Path(key.results_dir), cfg.to_dict())
    if tracker.where:
        record["logging"] = tracker.where
    with evaluator(agent, action_dim) as ev:
        schedule = EvalSchedule(cfg, key, ev, tracker, checkpointer, agent, optimizer, video_episodes,
                                resume.evaluations)
        label = f"train {cfg.task.name}/{cfg.method.name}/seed{cfg.seed}" if progress else ""
        try:
            losses = train(agent, data, optimizer, cfg.profile.epochs, batch_size, cfg.seed,
                           steps_per_epoch=steps_per_epoch, start_epoch=resume.epoch, losses=resume.losses,
                           after_epoch=schedule, progress=label)
        finally:
            tracker.close()
    checkpointer.save_final(cfg, agent, fshape, action_dim, stage.condition_extra)
    _finish_record(record, schedule, losses, data.timings, t_start)
    # Table F's "Time": one frame's representation at batch 1, in the profile's precision.
    record["timings"]["ms_per_frame_batch1"] = round(
        frame_latency_ms(encoder, stage.frame_condition, stage.probe, cfg.profile.precision), 3)
    checkpointer.clear_partial()
    return record


@contextlib.contextmanager
def torch_threads(n: int):
    """Run with ``n`` torch threads (0: leave them), restoring the previous count after."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _demo_frames_fn(cfg: RunConfig, demos):
    def frames() -> torch.Tensor:
        from bench.frames import demo_frames

        return torch.from_numpy(demo_frames(cfg.task, demos, cfg.profile.image_size))

    return frames


def run_one(task: str, method: str, seed: int, profile: str = "tiny", overrides: dict | None = None,
            results_dir: str | Path = "results", force: bool = False, progress: bool = False,
            video_episodes: int = 0, eval_workers: int | None = None) -> dict[str, Any]:
    """Run one (task, method, seed, profile) and write its record; returns the record.

    An existing ok record is returned as it is unless ``force``.  Invalid names or settings raise
    UserError before any work; a failure inside the run is recorded (status "failed") and returned; an ok
    record it replaces is kept beside it (``seed<k>.json.previous-ok-<time>``).
    """
    cfg = resolve_run(task, method, seed, profile, overrides)
    key = RunKey.of(cfg, results_dir)
    path = key.record
    existing = None if force else current_ok_record(path, cfg)
    if existing is not None:
        existing["_skipped"] = True
        return existing
    check_writable_dir(results_dir, "--results-dir")
    key.check_outputs()
    if path.exists():
        try:
            read_record(path)
        except UserError:  # kept for inspection rather than silently overwritten by this run's record
            set_aside(path, "corrupt", "is an unreadable record; redoing the run")
    if force and key.partial.exists():
        key.partial.unlink()
    try:
        with torch_threads(cfg.profile.torch_threads):
            record = execute(cfg, results_dir, progress=progress, video_episodes=video_episodes,
                             eval_workers=eval_workers)
        validate(record)  # e.g. a NaN evaluation: recorded as this run's failure, not raised after the work
    except KeyboardInterrupt:
        raise
    except Exception as e:  # noqa: BLE001 - any failure inside a run is recorded, the sweep goes on
        record = _failed_record(cfg, key, e)
        if current_ok_record(path) is not None:  # never lose a good result to a failed redo
            set_aside(path, "previous-ok", "was an ok record of this run; its redo failed, so it is kept aside")
    write_record(path, record)
    record["_path"] = str(path)
    return record
