"""Parameter counts as the paper counts them (Table F, Table 3), from the methods' own model objects.

Full-size models with random weights are built on the meta device (no memory, no arithmetic) by the same
builders a run uses; one probe frame through ``frame_features`` finds the modules that run.  The paper's
numbers are read from results/paper/params.csv (bench.paper).
"""
from pathlib import Path

import pytest
import torch

from bench import params
from bench.paper import paper_value
from bench.registry import METHODS


def paper(table, method, quantity):
    value = paper_value(table, method, quantity)
    assert value is not None, (table, method, quantity)
    return value


@pytest.mark.parametrize("method", ["scr", "orca", "vc1"])
def test_table_f_totals_and_learnable_counts_match_the_paper(method):
    counts = params.method_counts(method)
    assert round(counts["total"] / 1e6, 1) == paper("efficiency", method, "total_params")
    assert round(counts["learnable"] / 1e6, 1) == paper("efficiency", method, "learnable_params")


def test_what_the_count_leaves_out_of_sd():
    scr = params.method_counts("scr")
    orca = params.method_counts("orca")
    sd = params.sd_block_counts()
    # Never run: VAE decoder (49.49M) + U-Net up blocks + output head; the text encoder runs but is not counted.
    assert scr["not_run"] > sd["unet_up"] > 500e6
    assert round(scr["text_encoder"] / 1e6, 2) == 123.06 and orca["text_encoder"] == scr["text_encoder"]
    # ORCA = SCR + DINOv2-base + its learnable condition, and so are the paper's totals: no room for the text tower.
    dinov2 = (orca["total"] - scr["total"] - orca["learnable"]) / 1e6
    assert round(dinov2, 2) == 86.58
    paper_rest = (paper("efficiency", "orca", "total_params") - paper("efficiency", "scr", "total_params")
                  - paper("efficiency", "orca", "learnable_params"))
    assert round(paper_rest, 1) == round(dinov2, 1)
    assert round((sd["unet_down"] + sd["unet_mid"]) / 1e6, 1) == paper("table3", "scr-finetune", "learnable_params")


@pytest.mark.parametrize("method", ["scr-finetune", "scr-lora", "vc1-finetune", "vc1-roboadapter"])
def test_table3_learnable_counts(method):
    if method not in METHODS:
        pytest.skip(f"method {method!r} is not registered")
    assert round(params.method_counts(method)["learnable"] / 1e6, 1) == paper("table3", method, "learnable_params")


def test_a_module_that_does_not_run_is_not_counted():
    class Enc(torch.nn.Module):
        text = None

        def __init__(self):
            super().__init__()
            self.used, self.unused = torch.nn.Linear(3, 4), torch.nn.Linear(3, 100)
            self.scale = torch.nn.Parameter(torch.ones(1))  # owned by the top module, read without its forward

        def prepare(self, x):
            return x

        def features(self, x, context=None):
            return self.used(x) * self.scale

    counts = params.counted_parameters(Enc().requires_grad_(False), None, torch.zeros(1, 3))
    assert counts == {"total": 3 * 4 + 4 + 1, "learnable": 0, "frozen_run": 3 * 4 + 4 + 1, "not_run": 3 * 100 + 100,
                      "text_encoder": 0}


def test_paper_numbers_come_from_results_paper(tmp_path):
    import csv

    from bench import paper as paper_numbers
    from bench.errors import UserError

    with open(paper_numbers.paper_dir() / "params.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert paper_numbers.paper_dir() == Path(__file__).resolve().parent.parent / "results" / "paper"
    assert paper_numbers.paper_latency_ms() == {r["method"]: float(r["value"]) for r in rows
                                                if r["table"] == "efficiency" and r["quantity"] == "latency"}
    assert set(paper_numbers.paper_latency_ms()) == {"vc1", "scr", "orca"}
    assert paper_numbers.paper_value("efficiency", "nope", "total_params") is None
    # Another folder's numbers are that folder's: nothing is remembered from results/paper.
    (tmp_path / "params.csv").write_text("table,method,quantity,value,unit\nefficiency,orca,total_params,1.5,M\n"
                                         "efficiency,orca,latency,7.0,ms\n")
    assert paper_numbers.paper_value("efficiency", "orca", "total_params", tmp_path) == 1.5
    assert paper_numbers.paper_latency_ms(tmp_path) == {"orca": 7.0}
    with pytest.raises(UserError, match="params.csv is missing"):
        paper_numbers.paper_value("efficiency", "orca", "total_params", tmp_path / "nowhere")


@pytest.mark.slow
def test_bench_params_rows_all_match_the_paper():
    rows, _ = params.table()
    checked = [r for r in rows if r.paper_m is not None]
    assert len(checked) >= 8
    assert all(r.matches for r in checked), [(r.name, r.ours_m, r.paper_m) for r in checked if not r.matches]


def test_the_count_does_not_depend_on_traces_or_earlier_calls():
    """Traced stages (tiny SD, inference) skip module hooks: counting runs eagerly, so a run's count is the
    same before and after its features were computed."""
    from bench.build import build_condition, build_encoder, resolve_run
    from bench.data import frame_features

    cfg = resolve_run("pen", "scr", 0, "tiny")
    enc = build_encoder(cfg)
    cond = build_condition(cfg, enc, lambda: torch.zeros(1, 64, 64, 3, dtype=torch.uint8))
    probe = params.probe_input(cfg)
    before = params.counted_parameters(enc, cond, probe)
    with torch.no_grad():
        for _ in range(2):
            frame_features(enc, cond, torch.zeros(2, 64, 64, 3, dtype=torch.uint8))
    assert params.counted_parameters(enc, cond, probe) == before
    assert before["total"] > 0 and before["not_run"] > 0  # the VAE decoder and up blocks


def test_efficiency_table_reads_the_records_counts():
    from bench import table_model

    record = {"train": {"learnable_params": {"policy": 9, "compression": 9, "condition": 10_621_440, "encoder": 0},
                        "frozen_params": 1_066_000_000,  # the whole pipeline: not Table F's count
                        "counted_params": {"total": 480_082_560, "learnable": 10_621_440}},
              "timings": {"ms_per_frame": 9.0, "ms_per_frame_batch1": 48.2}}
    assert table_model.total_params(record) == 480_082_560 and table_model.learnable_params(record) == 10_621_440
    assert table_model.latency_ms(record) == 48.2
    del record["train"]["counted_params"], record["timings"]["ms_per_frame_batch1"]
    assert table_model.total_params(record) == 1_066_000_000 + 10_621_440 and table_model.latency_ms(record) == 9.0
