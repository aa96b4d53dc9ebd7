"""Recreate a recorded run's final checkpoint (checkpoints are not committed; records are).

``bench eval --run RECORD --retrain`` reruns the record's own settings (task, method, seed, profile,
overrides) into the record's results folder, which writes the checkpoint ``bench eval`` needs, and checks
that the rerun reproduces what the record says (every evaluation, every episode's metric and return, every
epoch's training loss).  The record itself is never rewritten.  A record made with other settings than
its names resolve to today (a default changed since) cannot be recreated this way and is refused.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.errors import UserError


@dataclass(frozen=True)
class Retrained:
    checkpoint: Path
    reproduced: bool
    #: What differs, in words ("" when reproduced).
    difference: str
    seconds: float
    #: The CPU model the record names ("" for records made before records named it), and this machine's.
    recorded_cpu: str = ""
    this_cpu: str = ""

    def cpu_note(self) -> str:
        """Why a rerun on another CPU may differ, or "" when the record names this machine's CPU."""
        if self.recorded_cpu == self.this_cpu:
            return ""
        made = f"on {self.recorded_cpu!r}" if self.recorded_cpu else "on a CPU it does not name"
        return (f"the record was made {made}, this machine is {self.this_cpu!r}: fp32 kernels round differently "
                "between CPU models (README, 'Reproducibility has a machine in it')")


def _plain(x: Any) -> Any:
    return json.loads(json.dumps(x, default=str))  # as a record stores it (exact float round trip)


def _evidence(record: dict[str, Any]) -> dict[str, Any]:
    """What a rerun must reproduce: evaluations (with each episode) and the training losses."""
    evals = [{"epoch": e["epoch"], "mean": e["mean"], "train_loss": e.get("train_loss"),
              "episodes": [(ep["seed"], ep["metric"], ep.get("return")) for ep in e["episodes"]]}
             for e in record.get("evaluations", [])]
    return _plain({"evaluations": evals, "loss": record.get("train", {}).get("loss")})


def difference(recorded: dict[str, Any], rerun: dict[str, Any]) -> str:
    """"" when ``rerun`` reproduces ``recorded``, else the first thing that differs."""
    a, b = _evidence(recorded), _evidence(rerun)
    if a == b:
        return ""
    for ea, eb in zip(a["evaluations"], b["evaluations"]):
        if ea == eb:
            continue
        where = f"evaluation at epoch {ea['epoch']}"
        if ea["mean"] != eb["mean"]:
            return f"{where}: mean {ea['mean']:.4g} recorded, {eb['mean']:.4g} now"
        if ea["train_loss"] != eb["train_loss"]:  # the same mean: say what does differ, to the digit
            return f"{where}: the same mean, training loss {ea['train_loss']!r} recorded, {eb['train_loss']!r} now"
        for (seed, metric, ret), (seed_b, metric_b, ret_b) in zip(ea["episodes"], eb["episodes"]):
            if (seed, metric, ret) != (seed_b, metric_b, ret_b):
                return (f"{where}: the same mean, episode from seed {seed}: metric {metric!r} / return {ret!r} "
                        f"recorded, {metric_b!r} / {ret_b!r} now (seed {seed_b})")
        return f"{where}: the same mean, {len(ea['episodes'])} episodes recorded, {len(eb['episodes'])} now"
    if len(a["evaluations"]) != len(b["evaluations"]):
        return f"{len(a['evaluations'])} evaluations recorded, {len(b['evaluations'])} now"
    return "the training losses differ"


def retrain(record_path: str | Path, progress: bool = True) -> Retrained:
    """Rerun the run recorded at ``record_path``; UserError (before any work) if it cannot be recreated."""
    import time

    from bench.build import resolve_run
    from bench.records import read_record
    from bench.runkey import RunKey
    from bench.runner import execute, record_is_current, torch_threads

    key = RunKey.from_record_path(record_path)
    record = read_record(record_path)
    if record.get("status") != "ok":
        raise UserError(f"run {str(record_path)!r} failed, so there is no result to recreate",
                        "rerun it with `bench run ... --force`")
    cfg = resolve_run(record["task"], record["method"], int(record["seed"]), record.get("profile_base", key.profile_base),
                      record.get("overrides") or None)
    if RunKey.of(cfg, key.results_dir) != key or not record_is_current(record, cfg):
        raise UserError(f"record {str(record_path)!r} was made with other settings than its names give today "
                        "(a default changed since), so retraining would not recreate it",
                        "rerun it with `bench run ... --force` (a new record), then evaluate that")
    t0 = time.time()
    with torch_threads(cfg.profile.torch_threads):
        rerun = execute(cfg, key.results_dir, progress=progress)
    if not key.checkpoint.exists():  # execute's job; say so rather than fail later on a missing file
        raise RuntimeError(f"retraining wrote no checkpoint at {key.checkpoint}")
    from bench.provenance import cpu_model

    diff = difference(record, rerun)
    return Retrained(key.checkpoint, not diff, diff, time.time() - t0,
                     str((record.get("machine") or {}).get("cpu_model", "")), cpu_model())
