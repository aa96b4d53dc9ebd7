import json

import pytest

from bench.errors import UserError
from bench.records import iter_records, read_record, record_path, validate, write_record


EVALUATIONS = [{"epoch": 1, "mean": 60.0, "episodes": [{"seed": 1, "metric": 60.0}]},
               {"epoch": 2, "mean": 80.0, "episodes": [{"seed": 1, "metric": 80.0}]}]


def make_record(**kw):
    rec = {
        "schema": 1, "status": "ok", "best": 80.0, "task": "hammer", "suite": "metaworld", "method": "scr",
        "seed": 0, "profile": "tiny", "metric": {"name": "success rate (%)", "rule": "..."},
        "protocol": {"demos": 5, "epochs": 2, "eval_every": 1, "eval_episodes": 2, "metric_rule": "...",
                     "camera": "corner", "image_size": 64, "history": 3},
        "evaluations": EVALUATIONS,
        "versions": {"mujoco": "3.3.0"}, "git_commit": "abc",
    }
    if isinstance(kw.get("best"), float) and "evaluations" not in kw:  # a record that agrees with its best
        rec["evaluations"] = [{"epoch": 1, "mean": kw["best"], "episodes": [{"seed": 1, "metric": kw["best"]}]}]
    rec.update(kw)
    return rec


def test_round_trip(tmp_path):
    path = record_path(tmp_path, "tiny", "metaworld", "hammer", "scr", 0)
    write_record(path, make_record())
    assert read_record(path) == make_record()
    assert [r["task"] for r in iter_records(tmp_path, "tiny")] == ["hammer"]
    assert not list(tmp_path.rglob("*.tmp")), "atomic writes leave no temporary files"


@pytest.mark.parametrize("broken,expect", [
    ({"best": None}, "finite numeric 'best'"),
    ({"status": "done"}, "status"),
    ({"protocol": {"demos": 5}}, "protocol lacks"),
    ({"status": "failed"}, "needs an 'error' object"),
    ({"status": "failed", "error": None}, "needs an 'error' object"),
    ({"best": float("nan")}, "finite numeric 'best'"),
    ({"seed": True}, "'seed' is a bool"),
    ({"evaluations": [1, 2]}, "every evaluation is an object"),
    ({"evaluations": [{"epoch": 1, "mean": "x", "episodes": []}]}, "finite mean"),
    ({"evaluations": [{"epoch": 1, "mean": 1.0, "episodes": [1]}]}, "episode objects"),
    ({"evaluations": [{"epoch": 1, "mean": 1.0, "episodes": [{"metric": float("inf")}]}]}, "finite metric"),
    ({"timings": {"seconds_total": "abc"}}, "every 'timings' value is a number"),
    ({"train": {"loss": ["x"]}}, "'train.loss' is a list of numbers"),
    ({"train": {"loss": 0.5}}, "'train.loss' is a list of numbers"),
    ({"train": {"loss": [0.5, float("nan")]}}, "finite in an ok record"),
    # the numbers must agree: a hand-edited best, a cut evaluation, a metric off its scale
    ({"best": 90.0, "evaluations": EVALUATIONS}, "'best' 90.0 is not the best evaluation's mean (80.0 at epoch 2)"),
    ({"best_epoch": 1}, "'best_epoch' 1 is not the best evaluation's epoch (2)"),
    ({"evaluations": []}, "at least one evaluation"),
    ({"evaluations": [{"epoch": 1, "mean": 80.0, "episodes": [{"seed": 1, "metric": 60.0}]}]},
     "the evaluation mean at epoch 1 is not the mean of its episodes"),
    ({"best": 800.0}, "lie in [0.0, 100.0]"),
    ({"best": 90.0, "evaluations": [{"epoch": 1, "mean": 90.0, "episodes": []}]}, "at epoch 1 has no episodes"),
    ({"best": 50.0, "evaluations": [{"epoch": 1, "mean": 50.0, "tasks": {"a": 100.0, "b": 0.0},
                                     "episodes": [{"task": "a", "metric": 0.0}, {"task": "b", "metric": 100.0}]}]},
     "task 'a''s mean at epoch 1 is not the mean of its episodes"),
])
def test_schema_rejects_bad_records(broken, expect):
    with pytest.raises(UserError) as e:
        validate(make_record(**broken))
    assert expect in e.value.problem


def test_a_consistent_record_passes_with_its_first_best_and_a_rounded_mean():
    evs = [{"epoch": 1, "mean": 100 / 3, "episodes": [{"metric": m} for m in (100.0, 0.0, 0.0)]},
           {"epoch": 2, "mean": 100 / 3, "episodes": [{"metric": m} for m in (0.0, 100.0, 0.0)]}]
    assert validate(make_record(best=100 / 3, best_epoch=1, evaluations=evs))["best"] == 100 / 3


def test_a_multitask_record_with_unequal_episodes_per_task_is_consistent():
    """The runner's mean is over episodes; per-task means over each task's own."""
    eps = [{"task": "a", "metric": 100.0}, {"task": "a", "metric": 0.0}, {"task": "b", "metric": 100.0}]
    ev = {"epoch": 1, "mean": 200 / 3, "tasks": {"a": 50.0, "b": 100.0}, "episodes": eps}
    assert validate(make_record(best=200 / 3, evaluations=[ev]))["best"] == 200 / 3


def test_a_failed_records_loss_may_end_non_finite():
    validate(make_record(status="failed", best=None, error={"type": "FloatingPointError", "message": "nan"},
                         train={"loss": [0.5, float("nan")]}, timings={"seconds_total": 3.0, "x": None}))


def test_missing_key_is_named(tmp_path):
    rec = make_record()
    del rec["seed"]
    path = tmp_path / "r.json"
    path.write_text(json.dumps(rec))
    with pytest.raises(UserError) as e:
        read_record(path)
    assert "missing 'seed'" in e.value.problem


def test_failed_write_leaves_no_record(tmp_path):
    path = record_path(tmp_path, "tiny", "metaworld", "hammer", "scr", 0)
    with pytest.raises(UserError):
        write_record(path, make_record(best=None))
    assert not path.exists()


def test_profile_records_collapse_copies_refuse_conflicts_and_skip_unreadable(tmp_path, capsys):
    from bench.records import profile_records

    path = record_path(tmp_path, "tiny-1a2b3c4d", "metaworld", "hammer", "scr", 0)
    write_record(path, make_record(profile="tiny-1a2b3c4d"))
    write_record(record_path(tmp_path, "tiny-1a2b3c4d", "metaworld", "hammer", "scr", 1),
                 make_record(profile="tiny-1a2b3c4d", seed=1))
    # A stray byte-identical copy (a backup beside the record) is one record, not a fourth seed.
    (path.parent / "seed0 (copy).json").write_text(path.read_text())
    # A truncated record of another run: reported in one line and skipped, the others are still read.
    broken = record_path(tmp_path, "tiny-1a2b3c4d", "metaworld", "assembly", "scr", 0)
    broken.parent.mkdir(parents=True)
    broken.write_text('{"schema": 1, "status": "o')
    recs = profile_records(tmp_path, "tiny-1a2b3c4d")
    assert sorted((r["task"], r["seed"]) for r in recs) == [("hammer", 0), ("hammer", 1)]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(broken) in err[0] and "skipping an unreadable record" in err[0]
    assert profile_records(tmp_path, "tiny") == []  # other labels are other runs
    # A different record claiming the same run: refused, naming both files.
    (path.parent / "seed0-other.json").write_text(json.dumps(make_record(profile="tiny-1a2b3c4d", best=10.0)))
    with pytest.raises(UserError) as e:
        profile_records(tmp_path, "tiny-1a2b3c4d")
    assert str(path) in e.value.problem and "seed0-other.json" in e.value.problem


def test_profile_labels_with_records_are_known(tmp_path):
    from bench.records import check_profile_label

    write_record(record_path(tmp_path, "tiny-1a2b3c4d", "metaworld", "hammer", "scr", 0),
                 make_record(profile="tiny-1a2b3c4d"))
    assert check_profile_label(tmp_path, "tiny") == "tiny"
    assert check_profile_label(tmp_path, "tiny-1a2b3c4d") == "tiny-1a2b3c4d"
    with pytest.raises(UserError, match="did you mean 'tiny-1a2b3c4d'"):
        check_profile_label(tmp_path, "tiny-1a2b3c4e")
    (tmp_path / "runs" / "tiny" / "metaworld").mkdir(parents=True)
    for mixing in ("", ".", "..", "tiny/metaworld", "tiny-1a2b3c4d/metaworld"):  # folders, but not one label's
        with pytest.raises(UserError, match="unknown profile"):
            check_profile_label(tmp_path, mixing)


@pytest.mark.parametrize("field", ["train", "timings", "config", "method_spec", "demos", "error"])
def test_a_field_of_the_wrong_type_makes_the_record_unreadable(tmp_path, field, capsys):
    from bench.records import profile_records

    path = record_path(tmp_path, "tiny", "metaworld", "hammer", "scr", 0)
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(make_record(**{field: "x"})))
    with pytest.raises(UserError, match=f"'{field}' is str, not dict"):
        read_record(path)
    assert profile_records(tmp_path, "tiny") == []
    assert "skipping an unreadable record" in capsys.readouterr().err


def test_a_record_that_is_not_utf8_is_unreadable_not_a_traceback(tmp_path):
    path = record_path(tmp_path, "tiny", "metaworld", "hammer", "scr", 0)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"\xff\xfe{")
    with pytest.raises(UserError, match="cannot read record"):
        read_record(path)


@pytest.mark.parametrize("said,where", [({"seed": 7}, "seed 7 (its place: 0)"),
                                        ({"task": "zzz"}, "task 'zzz' (its place: 'hammer')"),
                                        ({"profile": "small"}, "profile 'small' (its place: 'tiny')")])
def test_a_record_outside_its_own_place_is_skipped_by_tables_and_not_reused_by_runs(tmp_path, said, where, capsys):
    from bench.records import profile_records
    from bench.runkey import current_ok_record

    good = record_path(tmp_path, "tiny", "metaworld", "hammer", "scr", 1)
    write_record(good, make_record(seed=1))
    path = record_path(tmp_path, "tiny", "metaworld", "hammer", "scr", 0)
    write_record(path, make_record(best=55.0, **said))
    assert [r["seed"] for r in profile_records(tmp_path, "tiny")] == [1]
    err = capsys.readouterr().err
    assert "skipping a misplaced record" in err and where in err
    if "seed" in said or "task" in said:
        from bench.build import resolve_run

        assert current_ok_record(path, resolve_run("hammer", "scr", 0, "tiny", check_weights=False)) is None


def test_settings_no_result_depends_on_keep_the_label_and_the_record_current(tmp_path):
    """profile.seeds (the default seed list) and profile.eval_workers change no run's result: same label,
    and a record made with other values stays current; profile.seeds is the commands' default seed list."""

    from bench.build import resolve_run
    from bench.commands.run import default_seeds
    from bench.profiles import get_profile
    from bench.runkey import profile_label, record_is_current

    plain = resolve_run("hammer", "scr", 0, "tiny")
    for free in ({"profile.seeds": "5"}, {"profile.eval_workers": 2}):
        cfg = resolve_run("hammer", "scr", 0, "tiny", free)
        assert profile_label(cfg) == "tiny"
        assert record_is_current({"config": json.loads(json.dumps(cfg.to_dict(), default=str))}, plain)
    changed = resolve_run("hammer", "scr", 0, "tiny", {"profile.epochs": 3})
    assert profile_label(changed) != "tiny"
    assert not record_is_current({"config": json.loads(json.dumps(changed.to_dict(), default=str))}, plain)
    assert default_seeds(get_profile("tiny"), {"profile.seeds": "5,6"}) == (5, 6)
    assert default_seeds(get_profile("tiny"), {}) == (0, 1, 2)
