"""How long a sweep's missing runs will take, from the timings of records already made.

A run's cost depends on its profile, suite and method far more than on its task or seed (evaluation
episodes and horizons are per suite; the method decides the encoder and whether the condition trains), so
each planned run is priced at the median ``seconds_total`` of the ok records with the same profile label,
suite and method.  Runs with no such record are counted, not guessed.  The machine that made the records
is named: timings from another machine are a rough guide only.
"""
from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence


@dataclass(frozen=True)
class Estimate:
    seconds: float  # summed over the priced runs, before dividing by jobs
    priced: int
    unpriced: int
    records: int  # timed records the prices come from
    machines: tuple[str, ...]

    def line(self, jobs: int) -> str:
        if not self.priced:
            return f"no estimate: none of the {self.unpriced} runs has a timed record of its profile, suite and method"
        wall = self.seconds / max(1, jobs)
        text = (f"estimated {format_duration(wall)} for {self.priced} runs at --jobs {jobs} "
                f"(median time of {self.records} records of the same profile, suite and method")
        if self.machines:
            text += f", made on {', '.join(self.machines)}"
        text += ")"
        if self.unpriced:
            text += f"; {self.unpriced} more without a timed record"
        return text


def format_duration(seconds: float) -> str:
    minutes = int(round(seconds / 60))
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{max(minutes, 1)} min"


def _timings(suite_dir: Path, method: str) -> tuple[list[float], set[str]]:
    """``seconds_total`` of the ok records of ``method`` on any task under ``<label>/<suite>/``, and their
    machines."""
    seconds, machines = [], set()
    for path in sorted(suite_dir.glob(f"*/{method}/seed*.json")):
        try:
            record = json.loads(path.read_text())
            if record.get("status") == "ok":
                seconds.append(float(record["timings"]["seconds_total"]))
                machine = record.get("machine")
                if isinstance(machine, dict):
                    machines.add(f"{machine.get('cpus', '?')} cores ({machine.get('device', 'cpu')})")
        except (OSError, ValueError, KeyError, TypeError):
            continue  # an unreadable record prices nothing; tables and the runner report it
    return seconds, {m for m in machines if m}


def estimate(runs: Sequence) -> Estimate:
    """Price ``runs`` (sweep RunSpecs, or anything with ``run_key()``) from their siblings' records."""
    prices: dict[tuple[Path, str], float | None] = {}
    total, priced, unpriced, used, machines = 0.0, 0, 0, 0, set()
    for spec in runs:
        try:
            folder = spec.run_key().record.parent  # <results>/runs/<label>/<suite>/<task>/<method>
        except Exception:  # noqa: BLE001 - a run whose settings fail is reported by the plan, not priced
            unpriced += 1
            continue
        group = (folder.parent.parent, folder.name)  # (<label>/<suite>, method): any task prices it
        if group not in prices:
            seconds, found = _timings(*group)
            prices[group] = statistics.median(seconds) if seconds else None
            used += len(seconds)
            machines |= found
        price = prices[group]
        if price is None:
            unpriced += 1
        else:
            total += price
            priced += 1
    return Estimate(total, priced, unpriced, used, tuple(sorted(machines)))
