"""Multi-task runs (bench/multitask.py, suites/multitask.py): one shared policy over several tasks, the task
told through the condition, per-task metrics in one record; Table B's multi-task column from such records.

End to end on two MetaWorld tasks (one demo each, a few steps, 3-step episodes): the same code path as
``libero-long-multitask``, whose LIBERO frames would cost minutes to render in a test's fresh cache."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from torch import nn

from bench.errors import UserError
from bench.multitask import MultiTaskCondition, TaskTagged, share_parameters
from bench.registry import TASKS
from conditions.base import Condition, ConditionConfig
from suites.multitask import MultiTaskSpec

ROOT = Path(__file__).resolve().parent.parent
PAIR = "test-metaworld-pair"
MEMBERS = ("drawer-open", "button-press-topdown")
BUDGET = {"profile.demos": '{"metaworld": 1}', "profile.epochs": 1, "profile.steps_per_epoch": 2,
          "profile.upstream_steps_per_epoch": 1, "profile.eval_horizon": '{"metaworld": 3}'}


def _pair() -> str:
    if PAIR not in TASKS:
        TASKS.register(MultiTaskSpec.of(PAIR, MEMBERS), listed=False)
    return PAIR


def test_libero_entry_is_found_by_name_but_not_listed_as_a_simulator_task():
    spec = TASKS.get("libero-long-multitask")
    assert spec.members == ("libero-kitchen-3", "libero-living-1", "libero-study-1")
    assert spec.suite == "libero" and spec.horizon == 600 and spec.camera == "agentview" and spec.proprio_dim == 9
    assert "libero-long-multitask" not in TASKS.names() and all(t.name != spec.name for t in TASKS)
    with pytest.raises(UserError, match="no simulator of its own"):
        spec.make_env()


def test_members_must_agree_on_what_the_protocol_states_once():
    with pytest.raises(ValueError, match="disagree on"):
        MultiTaskSpec.of("bad", ("walker-walk", "reacher-easy"))  # cameras side vs fixed
    with pytest.raises(ValueError, match="two or more"):
        MultiTaskSpec.of("bad", ("walker-walk",))


class _Prompted(Condition):
    """A stand-in condition: a per-task prompt row plus a shared projection of the frame inputs."""

    def __init__(self, seed: int):
        super().__init__(ConditionConfig(name="stand-in"))
        g = torch.Generator().manual_seed(seed)
        self.task_prompt = nn.Parameter(torch.randn(1, 4, generator=g))
        self.proj = nn.Linear(4, 4)

    def forward(self, prepared, batch_size):
        return (self.task_prompt + self.proj(prepared))[:, None, :]


def test_task_prompts_stay_per_task_other_parts_are_shared_and_frames_route_to_their_task():
    conds = [_Prompted(0), _Prompted(1)]
    shared, per_task = share_parameters(conds)
    assert shared == ["proj"] and per_task == ["task_prompt"]
    assert conds[1].proj is conds[0].proj and conds[1].task_prompt is not conds[0].task_prompt
    mtc = MultiTaskCondition(conds)
    assert sum(p.numel() for p in mtc.parameters()) == 2 * 4 + 4 * 4 + 4  # shared weights counted once
    prepared = torch.randn(5, 4)
    tagged = TaskTagged(prepared, torch.tensor([1, 0, 1, 1, 0]))
    moved = tagged[torch.tensor([0, 1, 2, 3, 4])].to("cpu")  # a batch moves to the policy's device as one piece
    assert moved.device == torch.device("cpu") and len(moved) == 5
    out = mtc(moved, 5)
    for i, k in enumerate([1, 0, 1, 1, 0]):
        torch.testing.assert_close(out[i, 0], conds[k](prepared[i:i + 1], 1)[0, 0])
    out.sum().backward()  # gradients reach both task prompts and the shared projection
    assert conds[0].task_prompt.grad is not None and conds[1].task_prompt.grad is not None


@pytest.mark.parametrize("method", ["scr", "orca"])
def test_multitask_run_end_to_end_records_per_task_metrics(tmp_path, method):
    from bench.runner import run_one

    rec = run_one(_pair(), method, 0, "tiny", BUDGET, tmp_path)
    assert rec["status"] == "ok", rec.get("error")
    assert rec["task"] == PAIR and rec["suite"] == "metaworld"
    assert set(rec["demos"]["tasks"]) == set(MEMBERS) and rec["demos"]["count"] == 2
    assert rec["train"]["samples"] == 2 * 500 and rec["train"]["cached_features"] == (method == "scr")
    (ev,) = rec["evaluations"]
    assert [e["task"] for e in ev["episodes"]] == list(MEMBERS)  # one episode per task, same start seed
    assert {e["seed"] for e in ev["episodes"]} == {100_000}
    assert set(ev["tasks"]) == set(MEMBERS)
    assert ev["mean"] == pytest.approx(sum(ev["tasks"].values()) / 2) and rec["best"] == ev["mean"]
    assert set(rec["per_task"]) == set(MEMBERS)
    mt = rec["protocol"]["multitask"]
    assert mt["tasks"] == list(MEMBERS) and mt["eval_episodes_per_task"] == 1
    if method == "orca":  # one task prompt per task, the visual projection shared
        assert mt["per_task_condition_parts"] == ["task_prompt"] and mt["shared_condition_parts"] == ["visual_proj"]
        condition = rec["train"]["learnable_params"]["condition"]
        one_task = rec["train"]["counted_params"]["learnable"]  # what runs on one frame: one task's condition
        assert condition > one_task > 0  # the other task's prompt on top; the shared projection counted once
    else:
        assert mt["task_conditioning"].startswith("not told")
    path = Path(rec["_path"])
    assert json.loads(path.read_text())["per_task"] == rec["per_task"]
    assert run_one(_pair(), method, 0, "tiny", BUDGET, tmp_path).get("_skipped")  # its record is current


def test_multitask_runs_refuse_worker_evaluation(tmp_path):
    from bench.runner import run_one

    rec = run_one(_pair(), "scr", 0, "tiny", BUDGET, tmp_path, eval_workers=2)
    assert rec["status"] == "failed" and "--eval-workers 1" in rec["error"]["message"]


def test_table_b_multitask_column_renders_from_its_records():
    from bench.grids import get_grid
    from bench.records import iter_records
    from bench.tables import build_table, to_markdown

    recs = [r for r in iter_records(ROOT / "results", "tiny") if r["task"] == "libero-long-multitask"]
    if not recs:
        pytest.skip("no committed tiny libero-long-multitask records")
    table = build_table(get_grid("libero"), ROOT / "results", "tiny", n_boot=50)
    assert "libero-long-multitask" not in table.unregistered_tasks
    for method in {r["method"] for r in recs}:
        mine = [r["best"] for r in recs if r["method"] == method]
        cell = table.cell(method, "libero-long-multitask")
        assert cell["n"] == len(mine) and math.isclose(cell["mean"], sum(mine) / len(mine))
    assert "Multi-task" in to_markdown(table)


def test_bench_eval_refuses_a_multitask_record_before_any_work():
    import subprocess
    import sys

    record = Path(__file__).resolve().parents[1] / "results/runs/tiny/libero/libero-long-multitask/scr/seed0.json"
    assert record.exists(), "the committed Table B multi-task record"
    out = subprocess.run([sys.executable, "-c", "import sys; from bench.cli import main; sys.exit(main())", "eval",
                          "--run", str(record)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert "multi-task run" in out.stderr and "bench run --task libero-long-multitask" in out.stderr


def test_a_multitask_runs_demos_are_its_members_and_are_checked_before_any_work(tmp_path, monkeypatch):
    import bench.sweep as sw
    from bench.build import resolve_run
    from bench.demo_source import check_source
    from bench.errors import UserError

    check_source(resolve_run("libero-long-multitask", "orca", 0, "tiny"))  # the committed members' demos
    plan = sw.plan(["libero"], "tiny", (0,), str(tmp_path), validate=sw.startable)
    assert not plan.invalid and len(plan.runs) == 16  # the single-task and the multi-task column alike
    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path / "none"))
    with pytest.raises(UserError, match=r"no demonstrations at .*libero-kitchen-3\.npz"):
        check_source(resolve_run("libero-long-multitask", "orca", 0, "tiny"))
