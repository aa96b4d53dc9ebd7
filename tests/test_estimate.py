"""The sweep's time estimate: each missing run priced at the median time of its profile, suite and method's
records; runs without such records counted, not guessed; unreadable records ignored."""
import json

from bench.estimate import estimate, format_duration
from bench.sweep import RunSpec


def _record(results, task, method, seed, seconds, status="ok"):
    spec = RunSpec(task, "metaworld", method, seed, "tiny", str(results))
    path = spec.run_key().record
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"status": status, "timings": {"seconds_total": seconds},
                                "machine": {"cpus": "2", "device": "cpu"}}))
    return path


def test_missing_runs_are_priced_by_their_methods_records(tmp_path):
    _record(tmp_path, "hammer", "scr", 0, 100.0)
    _record(tmp_path, "hammer", "scr", 1, 300.0)
    _record(tmp_path, "assembly", "scr", 0, 200.0)
    _record(tmp_path, "assembly", "scr", 1, 9999.0, status="failed")  # a failed run prices nothing
    (_record(tmp_path, "bin-picking", "scr", 0, 1.0)).write_text("{not json")  # nor does a broken record
    _record(tmp_path, "hammer", "clip", 0, 50.0)
    runs = [RunSpec("drawer-open", "metaworld", "scr", s, "tiny", str(tmp_path)) for s in (0, 1)]
    runs.append(RunSpec("drawer-open", "metaworld", "vc1", 0, "tiny", str(tmp_path)))  # no vc1 record
    est = estimate(runs)
    assert (est.priced, est.unpriced, est.records) == (2, 1, 3)
    assert est.seconds == 2 * 200.0, "the median of 100, 300 and 200 s, for two runs"
    line = est.line(jobs=2)
    assert "estimated 3 min for 2 runs at --jobs 2" in line and "1 more without a timed record" in line
    assert "2 cores (cpu)" in line


def test_no_record_no_estimate(tmp_path):
    est = estimate([RunSpec("hammer", "metaworld", "scr", 0, "tiny", str(tmp_path))])
    assert est.priced == 0 and est.line(2).startswith("no estimate")


def test_durations_read_as_hours_and_minutes():
    assert format_duration(5 * 3600 + 7 * 60) == "5 h 07 min"
    assert format_duration(20) == "1 min"
