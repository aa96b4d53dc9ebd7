"""`bench eval --retrain`: a committed record without its checkpoint is recreated in one step, or refused
before any work; the full rerun (and its reproduction check) is README's `bench eval` in test_readme.py."""
import json
import shutil
from pathlib import Path

import pytest

from bench.cli import main
from bench.errors import UserError
from bench.retrain import difference, retrain

RECORD = Path(__file__).resolve().parents[1] / "results/runs/tiny/metaworld/hammer/scr/seed0.json"


@pytest.fixture
def record(tmp_path):
    dest = tmp_path / "results/runs/tiny/metaworld/hammer/scr/seed0.json"
    dest.parent.mkdir(parents=True)
    shutil.copy(RECORD, dest)
    return dest


def test_a_missing_checkpoint_names_the_one_step_fix(record, capsys):
    assert main(["eval", "--run", str(record)]) == 2
    err = capsys.readouterr().err
    assert "has no checkpoint" in err and "add --retrain" in err


def test_a_record_made_with_other_settings_is_refused_before_any_work(record, monkeypatch):
    rec = json.loads(record.read_text())
    rec["config"]["profile"]["epochs"] = rec["config"]["profile"]["epochs"] + 1  # as if a default changed since
    record.write_text(json.dumps(rec))
    import bench.runner

    monkeypatch.setattr(bench.runner, "execute", lambda *a, **k: pytest.fail("trained a stale record"))
    with pytest.raises(UserError, match="other settings than its names give today"):
        retrain(record)
    assert main(["eval", "--run", str(record), "--retrain"]) == 2


def test_more_videos_than_the_records_episodes_are_refused_before_retraining(record, monkeypatch, capsys):
    import bench.retrain

    monkeypatch.setattr(bench.retrain, "retrain", lambda *a, **k: pytest.fail("retrained first"))
    episodes = json.loads(record.read_text())["protocol"]["eval_episodes"]
    assert main(["eval", "--run", str(record), "--retrain", "--video", str(episodes + 1)]) == 2
    assert f"--video {episodes + 1} with {episodes} evaluated episodes" in capsys.readouterr().err


def test_difference_names_what_a_rerun_changed():
    rec = json.loads(RECORD.read_text())
    assert difference(rec, json.loads(RECORD.read_text())) == ""
    other = json.loads(RECORD.read_text())
    other["evaluations"][-1]["episodes"][0]["return"] += 1e-9  # the same mean, another episode return
    ep = rec["evaluations"][-1]["episodes"][0]
    said = difference(rec, other)
    assert said.startswith(f"evaluation at epoch {rec['evaluations'][-1]['epoch']}: the same mean, episode from seed "
                           f"{ep['seed']}: metric {ep['metric']!r} / return {ep['return']!r} recorded")
    assert repr(ep["return"] + 1e-9) in said  # what differs is shown, to the digit
    other = json.loads(RECORD.read_text())
    other["evaluations"][-1]["train_loss"] += 1e-9
    assert "the same mean, training loss" in difference(rec, other)
    other = json.loads(RECORD.read_text())
    other["train"]["loss"][0] += 1e-9
    assert difference(rec, other) == "the training losses differ"


def test_a_rerun_on_another_cpu_says_so():
    from pathlib import Path

    from bench.retrain import Retrained

    def note(recorded, here):
        return Retrained(Path("x.pt"), False, "losses differ", 1.0, recorded, here).cpu_note()

    assert note("AMD EPYC", "AMD EPYC") == ""  # the same CPU: a difference is a real one, with no excuse
    assert "made on 'Intel Xeon', this machine is 'AMD EPYC'" in note("Intel Xeon", "AMD EPYC")
    assert "on a CPU it does not name" in note("", "AMD EPYC")
