"""Result records: one JSON per (task, method, seed, profile), written atomically, schema-checked.

Path: ``<results>/runs/<profile label>/<suite>/<task>/<method>/seed<seed>.json``, the label being the
profile's name plus a hash of result-changing overrides (``bench.runkey``).  Tables read one label's records
through ``profile_records``.  Schema (version 1):

    schema        1
    status        "ok" | "failed"
    best          the reported metric: best over evaluations of the mean over episodes (null if failed)
    metric        {"name", "rule"}: e.g. "success rate (%)", "100 * success flag at the final step, ..."
    task, suite, method, seed, profile
    method_spec   {"encoder", "condition", "label", "finetune", ...}
    protocol      {"demos", "epochs", "eval_every", "eval_episodes", "eval_seed", "metric_rule", "camera",
                   "image_size", "history", "history_fusion", "proprio_dim", "horizon", "render"}
    evaluations   [{"epoch", "mean", "episodes": [{"seed", "metric", "return", "success_steps"}]}]
    train         {"loss": [per-epoch mean], "learnable_params": {group: count}, "frozen_params": n}
    config        the resolved profile, encoder and condition configs
    demos         {"checksum", "count", "seeds"}
    timings       {"seconds_total", "seconds_features", "seconds_train", "seconds_eval"}
    versions      package versions; git_commit; machine
    error         {"type", "message", "traceback"} when status is "failed"

An ok record's numbers must agree (``validate``): every metric in [0, 100], each evaluation's mean the mean of
its episodes (a multi-task run's per-task means each the mean of that task's episodes), ``best`` and
``best_epoch`` the first best evaluation's.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Iterator

from bench.errors import UserError
from bench.io import write_json

SCHEMA_VERSION = 1
REQUIRED = {
    "schema": int, "status": str, "task": str, "suite": str, "method": str, "seed": int, "profile": str,
    "metric": dict, "protocol": dict, "evaluations": list, "versions": dict, "git_commit": str,
}
#: Fields tables, reports and the runner read when a record has them: the right type or the record is unreadable.
OPTIONAL = {"method_spec": dict, "config": dict, "overrides": dict, "train": dict, "timings": dict, "demos": dict,
            "machine": dict, "error": dict}
#: A run's own record file; other ``seed*.json`` files beside it are stray copies.
OWN_NAME = re.compile(r"seed(\d+)\.json")
#: Every metric is a percentage: success rates, and DMC's normalised score (return / 10 over 1000 steps of
#: rewards in [0, 1]; 100 x return / steps on a capped episode).
METRIC_RANGE = (0.0, 100.0)
PROTOCOL_KEYS = ("demos", "epochs", "eval_every", "eval_episodes", "metric_rule", "camera", "image_size", "history")


def record_path(results_dir: str | Path, profile: str, suite: str, task: str, method: str, seed: int) -> Path:
    return Path(results_dir) / "runs" / profile / suite / task / method / f"seed{seed}.json"


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _finite(x) -> bool:
    return _number(x) and math.isfinite(x)


def _evaluation_ok(ev) -> bool:
    """What tables, figures and ``bench eval`` read from an evaluation."""
    return (isinstance(ev, dict) and isinstance(ev.get("epoch"), int) and _finite(ev.get("mean"))
            and isinstance(ev.get("episodes"), list)
            and all(isinstance(e, dict) and _finite(e.get("metric")) for e in ev["episodes"]))


def _inner_problems(record: dict[str, Any]) -> list[str]:
    """The numbers reports and figures add up inside the optional objects (``timings``, ``train.loss``)."""
    problems = []
    timings, train = record.get("timings"), record.get("train")
    if isinstance(timings, dict) and not all(_number(v) for v in timings.values() if v is not None):
        problems.append("every 'timings' value is a number")
    each = _finite if record.get("status") == "ok" else _number
    if isinstance(train, dict) and "loss" in train and not (
            isinstance(train["loss"], list) and all(each(x) for x in train["loss"])):
        problems.append("'train.loss' is a list of numbers (finite in an ok record)")
    return problems


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)


def _evaluation_problem(ev: dict) -> str | None:
    """An evaluation's mean is over its episodes (as the runner takes it); a multi-task one's ``tasks`` hold
    each task's mean over that task's episodes."""
    if not ev["episodes"]:
        return f"the evaluation at epoch {ev['epoch']} has no episodes"
    if not _close(ev["mean"], _mean([e["metric"] for e in ev["episodes"]])):
        return f"the evaluation mean at epoch {ev['epoch']} is not the mean of its episodes"
    tasks = ev.get("tasks")
    if isinstance(tasks, dict):
        for task, value in tasks.items():
            own = [e["metric"] for e in ev["episodes"] if e.get("task") == task]
            if not (_finite(value) and own and _close(value, _mean(own))):
                return f"task {task!r}'s mean at epoch {ev['epoch']} is not the mean of its episodes"
    return None


def _consistency_problems(record: dict[str, Any]) -> list[str]:
    """An ok record's numbers must agree with each other: tables read ``best``, figures the evaluations, and a
    record edited by hand or cut by a bad merge must not put a number in a table that its episodes deny."""
    evaluations = record["evaluations"]
    if not evaluations:
        return ["an ok record has at least one evaluation"]
    problems = []
    metrics = [e["metric"] for ev in evaluations for e in ev["episodes"]]
    if not all(METRIC_RANGE[0] <= m <= METRIC_RANGE[1] for m in metrics + [record["best"]]):
        problems.append(f"every metric and 'best' lie in {list(METRIC_RANGE)} (a success rate in %, DMC's return / 10)")
    problems += [p for p in map(_evaluation_problem, evaluations) if p][:1]
    top = max(evaluations, key=lambda ev: ev["mean"])  # the first best, as the runner picks it
    if not _close(record["best"], top["mean"]):
        problems.append(f"'best' {record['best']} is not the best evaluation's mean ({top['mean']} at epoch "
                        f"{top['epoch']})")
    elif record.get("best_epoch") is not None and record["best_epoch"] != top["epoch"]:
        problems.append(f"'best_epoch' {record['best_epoch']} is not the best evaluation's epoch ({top['epoch']})")
    return problems


def validate(record: dict[str, Any]) -> dict[str, Any]:
    if not isinstance(record, dict):
        raise UserError(f"a record is a JSON object, not {type(record).__name__}", "delete it and rerun that run")
    problems = []
    for key, typ in REQUIRED.items():
        if key not in record:
            problems.append(f"missing {key!r}")
        elif not isinstance(record[key], typ):
            problems.append(f"{key!r} is {type(record[key]).__name__}, not {typ.__name__}")
    for key, typ in OPTIONAL.items():
        if record.get(key) is not None and not isinstance(record[key], typ):
            problems.append(f"{key!r} is {type(record[key]).__name__}, not {typ.__name__}")
    problems += _inner_problems(record)
    if record.get("schema") not in (None, SCHEMA_VERSION) and "schema" not in [p.split("'")[1] for p in problems if "'" in p]:
        problems.append(f"schema {record.get('schema')} is not {SCHEMA_VERSION}")
    if record.get("status") not in ("ok", "failed"):
        problems.append("status must be 'ok' or 'failed'")
    if record.get("status") == "ok":
        if not _finite(record.get("best")):
            problems.append("an ok record needs a finite numeric 'best'")
        if isinstance(record.get("seed"), bool):
            problems.append("'seed' is a bool, not an integer")
        missing = [k for k in PROTOCOL_KEYS if k not in record.get("protocol", {})]
        if missing:
            problems.append(f"protocol lacks {', '.join(missing)}")
        evaluations = record.get("evaluations", [])
        if not isinstance(evaluations, list) or not all(_evaluation_ok(ev) for ev in evaluations):
            problems.append("every evaluation is an object with an integer epoch, a finite mean and a list of "
                            "episode objects, each with a finite metric")
        elif _finite(record.get("best")):
            problems += _consistency_problems(record)
    if record.get("status") == "failed" and not isinstance(record.get("error"), dict):
        problems.append("a failed record needs an 'error' object")
    if problems:
        raise UserError(f"record does not match schema {SCHEMA_VERSION}: {'; '.join(problems)}",
                        "regenerate it with `bench run ... --force`")
    return record


def write_record(path: str | Path, record: dict[str, Any]) -> Path:
    validate(record)
    write_json(path, record)
    return Path(path)


def read_record(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as e:  # ValueError: not JSON, or not UTF-8 text
        raise UserError(f"cannot read record {str(path)!r}: {e}", "delete it and rerun that run") from e
    try:
        return validate(record)
    except UserError as e:
        raise UserError(f"{path}: {e.problem}", e.fix) from e


def iter_records(results_dir: str | Path, profile: str | None = None, status: str | None = "ok") -> Iterator[dict]:
    root = Path(results_dir) / "runs"
    if profile:
        root = root / profile
    for path in sorted(root.rglob("seed*.json")):
        rec = read_record(path)
        if status is None or rec["status"] == status:
            rec["_path"] = str(path)
            yield rec


def profile_records(results_dir: str | Path, label: str, status: str | None = None) -> list[dict[str, Any]]:
    """Every record of one profile label (``tiny``, ``paper`` or an override label ``tiny-1a2b3c4d``), one per
    (task, method, seed), each with ``_path``; what tables read.

    A record that cannot be read (not JSON, wrong schema) is reported in one line naming the file and
    skipped: it cannot stop tables it is no part of.  Copies of one run's record collapse to one; two
    different records claiming the same (task, method, seed) are refused, naming both files.
    """
    from bench.io import warn

    root = Path(results_dir) / "runs" / label
    kept: dict[tuple[str, str, int], dict[str, Any]] = {}
    # A run's own file (seed<k>.json) first: it is the one kept, and named, when a stray copy is there too.
    paths = sorted(root.rglob("seed*.json"), key=lambda p: (OWN_NAME.fullmatch(p.name) is None, str(p)))
    for path in paths:
        try:
            rec = read_record(path)
        except UserError as e:  # its problem names the file
            warn(f"skipping an unreadable record: {e.problem}")
            continue
        if status is not None and rec["status"] != status:
            continue
        misplaced = misplacement(rec, path, root)
        if misplaced:
            warn(f"skipping a misplaced record: {path} {misplaced}")
            continue
        key = (rec["task"], rec["method"], rec["seed"])
        other = kept.get(key)
        if other is not None:
            if rec == {k: v for k, v in other.items() if k != "_path"}:
                continue
            raise UserError(f"two different records for {key[0]} / {key[1]} / seed {key[2]} under profile {label!r}: "
                            f"{other['_path']} and {path}",
                            "delete the one that is not the run's (its place is runs/<profile>/<suite>/<task>/<method>/"
                            "seed<k>.json)")
        rec["_path"] = str(path)
        kept[key] = rec
    return list(kept.values())


def misplacement(record: dict[str, Any], path: Path, label_root: Path) -> str:
    """"" when ``record`` says the run whose place ``path`` is under ``label_root`` (``<results>/runs/<label>``;
    a stray copy beside a run's own file is compared on its folders), else what differs: a copied or edited
    file must not count as another run."""
    from bench.runkey import RunKey

    try:
        suite, task, method = path.relative_to(label_root).parts[:3]
    except ValueError:
        return f"is not under {label_root}"
    own = OWN_NAME.fullmatch(path.name)
    key = RunKey(label_root.parent.parent, label_root.name, suite, task, method,
                 int(own.group(1)) if own else record["seed"])
    wrong = key.mismatches(record)
    return f"says {', '.join(wrong)}" if wrong else ""


def record_labels(results_dir: str | Path) -> list[str]:
    """The profile labels with a folder of records under ``<results>/runs/`` (``tiny``, ``small-1a2b3c4d``, ...)."""
    runs = Path(results_dir) / "runs"
    return sorted(p.name for p in runs.iterdir() if p.is_dir()) if runs.is_dir() else []


def check_profile_label(results_dir: str | Path, label: str) -> str:
    """``label`` if it is a profile or has records under ``<results>/runs/`` (override labels such as
    ``tiny-1a2b3c4d`` exist only there); else UserError listing the labels that do."""
    from bench.errors import unknown_name
    from bench.profiles import PROFILES

    runs = Path(results_dir) / "runs"
    if label in PROFILES or (re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]*", label) and (runs / label).is_dir()):
        return label  # a label is one folder name: "", "tiny/metaworld" or ".." would mix or escape profiles
    have = sorted({*PROFILES, *record_labels(results_dir)})
    raise unknown_name("profile", label, have, hint=f"labels with records are the folders of {runs}")
