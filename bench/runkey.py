"""A run's identity, computed in one place: the profile label and every path a run owns.

A run is (task, method, seed, profile label).  The label is the profile's name, plus a hash of any
result-changing overrides (``tiny-1a2b3c4d``), so runs with other settings never share a record with
(and are never skipped as) the profile's own runs.  The runner, the sweep's plan, ``bench eval``,
``bench attention`` and ``bench table`` all find a run's files through ``RunKey``, and decide whether a run
is finished with ``current_ok_record``:

    <results>/runs/<label>/<suite>/<task>/<method>/seed<k>.json          record
    <results>/checkpoints/<label>/<suite>/<task>/<method>/seed<k>.pt     final trained state
    <results>/checkpoints/<label>/.../seed<k>.partial.pt                 resume point (deleted at the end)
    <results>/videos/<label>/<task>/<method>/seed<k>_ep<e>.mp4           videos
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.errors import UserError


def result_overrides(overrides: dict[str, Any]) -> dict[str, Any]:
    """The overrides a run's result depends on: not logging.*, nor the profile's RESULT_FREE settings."""
    from bench.profiles import RESULT_FREE

    free = {f"profile.{k}" for k in RESULT_FREE}
    return {k: v for k, v in overrides.items() if not k.startswith("logging.") and k not in free}


def profile_label(cfg) -> str:
    """The profile's name, plus a hash of the overrides that change results (logging never does)."""
    from bench.io import stable_hash

    changed = result_overrides(cfg.overrides())
    return cfg.profile.name if not changed else f"{cfg.profile.name}-{stable_hash(changed, 8)}"


@dataclass(frozen=True)
class RunKey:
    results_dir: Path
    label: str
    suite: str
    task: str
    method: str
    seed: int

    @classmethod
    def of(cls, cfg, results_dir: str | Path = "results") -> "RunKey":
        """The key of a resolved ``bench.build.RunConfig``."""
        return cls(Path(results_dir), profile_label(cfg), cfg.task.suite, cfg.task.name, cfg.method.name, int(cfg.seed))

    @classmethod
    def resolve(cls, task: str, method: str, seed: int, profile: str = "tiny", overrides: dict | None = None,
                results_dir: str | Path = "results") -> "RunKey":
        """The key of a run given by names (resolves its config; weights are not looked for)."""
        from bench.build import resolve_run

        return cls.of(resolve_run(task, method, seed, profile, overrides, check_weights=False), results_dir)

    @classmethod
    def from_record_path(cls, path: str | Path) -> "RunKey":
        """The key of the run whose record is at ``path`` (``<results>/runs/<label>/<suite>/<task>/<method>/
        seed<k>.json``); UserError for a path that is not a run's record place."""
        path = Path(path)
        parts = path.parts
        if len(parts) < 6 or parts[-6] != "runs" or not (path.name.startswith("seed") and path.suffix == ".json"):
            raise UserError(f"{str(path)!r} is not a run's record path",
                            "give <results>/runs/<profile>/<suite>/<task>/<method>/seed<k>.json")
        try:
            seed = int(path.stem[len("seed"):])
        except ValueError as e:
            raise UserError(f"{str(path)!r} does not name a seed", "records are named seed<k>.json") from e
        return cls(path.parents[5], parts[-5], parts[-4], parts[-3], parts[-2], seed)

    @property
    def profile_base(self) -> str:
        return self.label.split("-", 1)[0] if "-" in self.label and _is_hash(self.label.split("-", 1)[1]) else self.label

    @property
    def name(self) -> str:
        """``<label>/<task>/<method>/seed<k>``: the run in logs, trackers and messages."""
        return f"{self.label}/{self.task}/{self.method}/seed{self.seed}"

    def _rel(self) -> Path:
        return Path(self.label) / self.suite / self.task / self.method

    @property
    def record(self) -> Path:
        return self.results_dir / "runs" / self._rel() / f"seed{self.seed}.json"

    @property
    def checkpoint(self) -> Path:
        return self.results_dir / "checkpoints" / self._rel() / f"seed{self.seed}.pt"

    @property
    def partial(self) -> Path:
        return self.results_dir / "checkpoints" / self._rel() / f"seed{self.seed}.partial.pt"

    def video(self, episode_seed: int) -> Path:
        return self.results_dir / "videos" / self.label / self.task / self.method / f"seed{self.seed}_ep{episode_seed}.mp4"

    def check_outputs(self) -> None:
        """No file stands where this run's record, checkpoint or video folders go (``runs`` or a label folder
        made a file): found before the run's work, not when its record is written after it."""
        from bench.io import blocking_file

        for out in (self.record, self.checkpoint, self.video(0)):
            blocker = blocking_file(out.parent)
            if blocker is not None:
                raise UserError(f"{str(blocker)!r} is a file where run {self.name} writes its folders",
                                f"move it away (its place is a folder under {str(self.results_dir)!r})")

    def identity(self) -> dict[str, Any]:
        """What a record at this key's path must say about itself, by record field."""
        return {"profile": self.label, "suite": self.suite, "task": self.task, "method": self.method, "seed": self.seed}

    def mismatches(self, record: dict[str, Any]) -> list[str]:
        """The fields where ``record`` says another run than this key's, as "field 'said' (its place: 'key')"."""
        return [f"{k} {record.get(k)!r} (its place: {v!r})" for k, v in self.identity().items() if record.get(k) != v]

    def matches(self, record: dict[str, Any]) -> bool:
        """Whether ``record`` is this run's."""
        return not self.mismatches(record)


# --- is a run finished?  (the runner's skip check and the sweep plan's: one function) --------------------
def current_ok_record(path: str | Path, cfg=None) -> dict[str, Any] | None:
    """The record at ``path`` if it is ok and (given ``cfg``) made with today's settings; else None
    (missing, unreadable, failed or stale: the run is redone)."""
    from bench.records import read_record

    path = Path(path)
    if not path.exists():
        return None
    try:
        record = read_record(path)
    except UserError:
        return None
    try:  # a record copied or edited into another run's place is not that run's
        own = RunKey.from_record_path(path).matches(record)
    except UserError:
        own = cfg is None  # a path outside the layout: only a caller without a run asks about one
    ok = record["status"] == "ok" and own and (cfg is None or record_is_current(record, cfg))
    return record if ok else None


def record_is_current(record: dict[str, Any], cfg) -> bool:
    """True unless the record was made with other settings than ``cfg`` resolves to today (a profile,
    encoder or condition default changed since): such a record is stale and the run is redone."""
    import json

    if "config" not in record:
        return True
    now = json.loads(json.dumps(cfg.to_dict(), default=str))
    then = record["config"]
    if set(now) != set(then):
        return False
    if isinstance(now.get("profile"), dict) and isinstance(then.get("profile"), dict):
        suite, used = cfg.task.suite, encoders_used(now)
        now, then = ({**c, "profile": profile_view(c["profile"], suite, used)} for c in (now, then))
    sections = {"profile": cfg.profile, "encoder": cfg.encoder, "condition": cfg.condition, "method": cfg.method}
    return all(_same_settings(now[k], then[k], sections.get(k)) for k in now) and _same_demos(record, cfg)


def _same_demos(record: dict[str, Any], cfg) -> bool:
    """False when the run's generated demonstrations changed since the record (e.g. a new expert made them)."""
    from suites.demos import demo_path

    then = (record.get("demos") or {}).get("checksum")
    if then is None or cfg.profile.demo_source != "generated":
        return True
    path = demo_path(cfg.task.name)
    if not path.exists():
        return True  # the run itself stops with the error that names the fix
    return _demos_checksum(cfg.task.name, path.stat().st_mtime_ns, cfg.profile.demos_for(cfg.task.suite)) == then


@functools.lru_cache(maxsize=64)
def _demos_checksum(task: str, mtime_ns: int, n: int) -> str | None:
    """The checksum the runner records for the first ``n`` demos (``mtime_ns``: the file's, as a cache key);
    None when the file cannot give them (the run then stops with the error naming the fix)."""
    from bench.errors import UserError
    from suites.demos import load_demos

    try:
        return load_demos(task, n).checksum()
    except UserError:
        return None


def encoders_used(config: dict[str, Any]) -> set[str]:
    """Registered encoder names a run builds, from its config's dict form (``RunConfig.to_dict()`` or a
    record's ``config``): its own, and any its condition or method names (ORCA's visual encoder)."""
    from bench.registry import ENCODERS

    names = set(ENCODERS.names())
    used = {(config.get("encoder") or {}).get("name")} - {None}
    for section in ("condition", "method"):
        fields = config.get(section)
        used |= {v for v in (fields.values() if isinstance(fields, dict) else ()) if isinstance(v, str) and v in names}
    return used


def profile_view(profile: dict[str, Any], suite: str, encoders: set[str]) -> dict[str, Any]:
    """The part of a profile a run of ``suite`` with ``encoders`` depends on: per-suite entries of its own
    suite only and settings of its own encoders only, so adding a suite or an encoder to a profile leaves
    every other run's record current."""
    from bench.profiles import RESULT_FREE, SUITE_FIELDS

    view = {k: v for k, v in profile.items() if k not in RESULT_FREE}
    for key in SUITE_FIELDS:
        if isinstance(view.get(key), dict):
            view[key] = {s: v for s, v in view[key].items() if s == suite}
    if isinstance(view.get("encoder_settings"), dict):
        view["encoder_settings"] = {n: v for n, v in view["encoder_settings"].items() if n in encoders}
    return view


def _same_settings(now: Any, then: Any, config: Any) -> bool:
    """Equal, except that a setting added to a config class since the record was made counts as equal when
    it is at its declared default (new settings default to the old behaviour; any other value is not the
    record's run)."""
    import dataclasses
    import json

    if now == then or not (isinstance(now, dict) and isinstance(then, dict)) or not dataclasses.is_dataclass(config):
        return now == then
    if set(then) - set(now):
        return False  # a setting the record has is gone: the code changed under it
    defaults = {f.name: f.default if f.default is not dataclasses.MISSING else
                (f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING)
                for f in dataclasses.fields(config)}
    for key in now:
        if key in then:
            if now[key] != then[key]:
                return False
        elif key not in defaults or defaults[key] is dataclasses.MISSING or \
                now[key] != json.loads(json.dumps(defaults[key], default=str)):
            return False
    return True


def _is_hash(text: str) -> bool:
    return len(text) == 8 and all(c in "0123456789abcdef" for c in text)


def checkpoint_for(run: str | Path) -> Path:
    """The final checkpoint of ``--run``: a checkpoint path as it is, or a record's run key's checkpoint."""
    path = Path(run)
    if path.suffix == ".pt":
        return path
    return RunKey.from_record_path(path).checkpoint
