"""One run = (task, method, seed, profile): demos -> frozen cache -> behaviour cloning with periodic online
evaluation -> one record.

A run checkpoints after every evaluation (``results/checkpoints/...partial.pt``) and resumes there when
restarted; the record is written atomically at the end, so a killed run leaves no partial record.  A run
that fails is recorded as failed (status, error) and the caller goes on.
"""
from __future__ import annotations

import contextlib
import time
import traceback
from pathlib import Path
from typing import Any

import torch

from bench.build import RunConfig, build_agent, build_condition, build_encoder, resolve_run
from bench.data import build_tensors
from bench.errors import UserError
from bench.evaluate import AgentSpec, Evaluator, write_video
from bench.io import load_torch, save_torch, stable_hash
from bench.provenance import git_commit, machine, package_versions
from bench.records import SCHEMA_VERSION, read_record, record_path, write_record
from bench.tracking import Tracker
from bench.train import make_optimizer, train
from suites.render import RENDER_SETTINGS


def profile_label(cfg: RunConfig) -> str:
    """The profile's name, plus a hash of any result-changing overrides: runs with other settings never
    share a record path with (and are never skipped as) the profile's own runs."""
    changed = {k: v for k, v in cfg.overrides().items() if not k.startswith("logging.")}
    return cfg.profile.name if not changed else f"{cfg.profile.name}-{stable_hash(changed, 8)}"


def run_record_path(results_dir: str | Path, cfg: RunConfig) -> Path:
    return record_path(results_dir, profile_label(cfg), cfg.task.suite, cfg.task.name, cfg.method.name, cfg.seed)


def checkpoint_path(results_dir: str | Path, cfg: RunConfig, partial: bool = False) -> Path:
    p = run_record_path(results_dir, cfg)
    rel = p.relative_to(Path(results_dir) / "runs")
    out = Path(results_dir) / "checkpoints" / rel.with_suffix(".partial.pt" if partial else ".pt")
    return out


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


def _base_record(cfg: RunConfig) -> dict[str, Any]:
    return {
        "schema": SCHEMA_VERSION, "status": "running", "best": None,
        "metric": {"name": cfg.task.metric_name(), "rule": cfg.task.metric_rule()},
        "task": cfg.task.name, "suite": cfg.task.suite, "method": cfg.method.name, "seed": cfg.seed,
        "profile": profile_label(cfg), "profile_base": cfg.profile.name,
        "method_spec": {"encoder": cfg.method.encoder, "condition": cfg.method.condition,
                        "label": cfg.method.label, "finetune": cfg.method.finetune,
                        "backbone": type(cfg.encoder).backbone},
        "protocol": protocol(cfg), "evaluations": [], "config": cfg.to_dict(), "overrides": cfg.overrides(),
        "versions": package_versions(), "git_commit": git_commit(), "machine": machine(),
        "torch_threads": torch.get_num_threads(),
    }


def execute(cfg: RunConfig, results_dir: str | Path = "results", progress: bool = False,
            video_episodes: int = 0, eval_workers: int | None = None) -> dict[str, Any]:
    """Run ``cfg`` to completion (resuming a checkpoint if one exists) and return the ok record."""
    from bench.demo_source import run_demos

    t_start = time.time()
    record = _base_record(cfg)
    demos = run_demos(cfg)  # profile.demo_source: generated here, or imported CortexBench episodes
    record["demos"] = {"checksum": demos.checksum(), "count": len(demos.episodes),
                       "seeds": [e.seed for e in demos.episodes], "expert": demos.meta.get("expert", {})}
    torch.manual_seed(cfg.seed)
    encoder = build_encoder(cfg)
    frames_fn = _demo_frames_fn(cfg, demos)
    condition_extra = {"demos": demos.checksum(), "image_size": cfg.profile.image_size}
    condition = build_condition(cfg, encoder, frames_fn, extra=condition_extra)
    data, fshape = build_tensors(cfg, demos, encoder, condition, progress=progress)
    action_dim = int(data.actions.shape[1])
    agent = build_agent(cfg, encoder, condition, fshape, action_dim)
    optimizer = make_optimizer(agent, cfg.profile.lr)
    record["train"] = {"learnable_params": agent.learnable_parameter_groups(),
                       "frozen_params": sum(p.numel() for p in agent.parameters() if not p.requires_grad),
                       "samples": len(data), "cached_features": data.cached_features, "feature_shape": list(fshape)}

    steps_per_epoch, batch_size = cfg.profile.steps_per_epoch, cfg.profile.batch_size
    if not data.cached_features:
        steps_per_epoch = cfg.profile.upstream_steps_per_epoch or steps_per_epoch
        batch_size = cfg.profile.upstream_batch_size or batch_size
    full_pass = -(-len(data) // batch_size)
    steps_per_epoch = min(steps_per_epoch, full_pass) if steps_per_epoch else full_pass
    record["train"].update(steps_per_epoch=steps_per_epoch, batch_size=batch_size)
    partial = checkpoint_path(results_dir, cfg, partial=True)
    start_epoch, losses, evaluations = 0, [], []
    if partial.exists():
        ck = load_torch(partial)
        if ck.get("config") == cfg.to_dict():
            agent.load_trainable_state(ck["agent"])
            optimizer.load_state_dict(ck["optimizer"])
            start_epoch, losses, evaluations = ck["epoch"], ck["losses"], ck["evaluations"]
            record["resumed_from_epoch"] = start_epoch

    spec = AgentSpec(cfg.task.name, cfg.method.name, cfg.seed, cfg.profile.name, cfg.overrides(), fshape, action_dim,
                     condition_extra)
    workers = eval_workers if eval_workers is not None else cfg.profile.eval_workers
    eval_epochs = set(cfg.profile.eval_epochs())
    episodes = cfg.profile.eval_episodes_for(cfg.task.suite)
    timings = {"seconds_train": 0.0, "seconds_eval": 0.0}
    videos: list[str] = []
    latency: list[float] = []

    run_name = f"{cfg.profile.name}/{cfg.task.name}/{cfg.method.name}/seed{cfg.seed}"
    tracker = Tracker(cfg.logging, run_name, Path(results_dir), cfg.to_dict())
    if tracker.where:
        record["logging"] = tracker.where
    with Evaluator(agent, cfg, spec, workers, progress=progress) as evaluator:
        t_train = time.time()

        def after_epoch(epoch: int, epoch_losses: list[float]) -> None:
            nonlocal t_train
            tracker.log(epoch, {"train/loss": epoch_losses[-1]})
            if epoch not in eval_epochs:
                return
            timings["seconds_train"] += time.time() - t_train
            t_eval = time.time()
            last = epoch == cfg.profile.epochs
            eps = evaluator(episodes, video_episodes if last else 0)
            for i, ep in enumerate(eps):
                frames = ep.pop("_video", None)
                if frames is not None:
                    vp = Path(results_dir) / "videos" / cfg.profile.name / cfg.task.name / cfg.method.name / \
                        f"seed{cfg.seed}_ep{ep['seed']}.mp4"
                    videos.append(str(write_video(vp, frames)))
            mean = float(sum(e["metric"] for e in eps) / len(eps))
            latency.append(evaluator.last_ms_per_frame)
            evaluations.append({"epoch": epoch, "mean": mean, "train_loss": epoch_losses[-1], "episodes": eps})
            tracker.log(epoch, {"eval/mean": mean})
            timings["seconds_eval"] += time.time() - t_eval
            if not last:
                save_torch(partial, {"config": cfg.to_dict(), "epoch": epoch, "losses": epoch_losses,
                                     "evaluations": evaluations, "agent": agent.trainable_state(),
                                     "optimizer": optimizer.state_dict()})
            t_train = time.time()

        label = f"train {cfg.task.name}/{cfg.method.name}/seed{cfg.seed}" if progress else ""
        try:
            losses = train(agent, data, optimizer, cfg.profile.epochs, batch_size, cfg.seed,
                           steps_per_epoch=steps_per_epoch, start_epoch=start_epoch, losses=losses, after_epoch=after_epoch, progress=label)
        finally:
            tracker.close()

    save_torch(checkpoint_path(results_dir, cfg), {"config": cfg.to_dict(), "overrides": cfg.overrides(),
                                                   "task": cfg.task.name, "method": cfg.method.name,
                                                   "seed": cfg.seed, "profile": cfg.profile.name,
                                                   "feature_shape": list(fshape), "action_dim": action_dim,
                                                   "condition_extra": condition_extra,
                                                   "agent": agent.trainable_state()})
    best = max(evaluations, key=lambda e: e["mean"])
    record.update(status="ok", best=best["mean"], best_epoch=best["epoch"], last=evaluations[-1]["mean"],
                  evaluations=evaluations)
    record["train"]["loss"] = losses
    record["timings"] = {**data.timings, **{k: round(v, 2) for k, v in timings.items()},
                         "seconds_total": round(time.time() - t_start, 2),
                         # Encoder + condition + policy forward per frame during evaluation (batched over
                         # the lockstep episodes; rendering and physics excluded).
                         "ms_per_frame": round(sum(latency) / len(latency), 3) if latency else None}
    if videos:
        record["videos"] = videos
    if partial.exists():
        partial.unlink()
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


def current_ok_record(path: str | Path, cfg: RunConfig | None = None) -> dict[str, Any] | None:
    """The record at ``path`` if it is ok and (given ``cfg``) made with today's settings; else None
    (missing, unreadable, failed or stale: the run is redone)."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        record = read_record(path)
    except UserError:
        return None
    ok = record["status"] == "ok" and (cfg is None or record_is_current(record, cfg))
    return record if ok else None


def record_is_current(record: dict[str, Any], cfg: RunConfig) -> bool:
    """True unless the record was made with other settings than ``cfg`` resolves to today (a profile,
    encoder or condition default changed since): such a record is stale and the run is redone."""
    import json

    if "config" not in record:
        return True
    return record["config"] == json.loads(json.dumps(cfg.to_dict(), default=str))


def run_one(task: str, method: str, seed: int, profile: str = "tiny", overrides: dict | None = None,
            results_dir: str | Path = "results", force: bool = False, progress: bool = False,
            video_episodes: int = 0, eval_workers: int | None = None) -> dict[str, Any]:
    """Run one (task, method, seed, profile) and write its record; returns the record.

    An existing ok record is returned as it is unless ``force``.  Invalid names or settings raise
    UserError before any work; a failure inside the run is recorded (status "failed") and returned.
    """
    cfg = resolve_run(task, method, seed, profile, overrides)
    path = run_record_path(results_dir, cfg)
    existing = None if force else current_ok_record(path, cfg)
    if existing is not None:
        existing["_skipped"] = True
        return existing
    if force:
        partial = checkpoint_path(results_dir, cfg, partial=True)
        if partial.exists():
            partial.unlink()
    try:
        with torch_threads(cfg.profile.torch_threads):
            record = execute(cfg, results_dir, progress=progress, video_episodes=video_episodes,
                             eval_workers=eval_workers)
    except KeyboardInterrupt:
        raise
    except Exception as e:  # noqa: BLE001 - any failure inside a run is recorded, the sweep goes on
        record = _base_record(cfg)
        record.update(status="failed", error={
            "type": type(e).__name__,
            "message": e.problem + (f" -- {e.fix}" if e.fix else "") if isinstance(e, UserError) else str(e),
            "user_error": isinstance(e, UserError),
            "traceback": traceback.format_exc(limit=20),
        })
    write_record(path, record)
    record["_path"] = str(path)
    return record

