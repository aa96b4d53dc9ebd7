"""Cross-attention capture: probabilities per token, processors restored, the figure and the command."""
import pytest
import torch

from bench.attention import (AttentionStore, capture_cross_attention, checkpoint_for, cross_attention,
                             default_rows, attention_figure, label_groups)
from bench.errors import UserError
from bench.registry import CONDITIONS, ENCODERS, TASKS
from conditions.base import ConditionInputs


@pytest.fixture(scope="module")
def enc():
    return ENCODERS.get("sd15").build("tiny", 0)


@pytest.fixture(scope="module")
def frames():
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8, generator=g)


def condition(name, enc, frames, tmp_path, task="button-press-topdown"):
    spec = TASKS.get(task)
    return CONDITIONS.get(name).build(ConditionInputs(
        task_name=spec.name, prompt_name=spec.prompt_name, caption=spec.caption, text=enc.text, encoder=enc,
        frames=lambda: frames, model_size="tiny", seed=0, textual_inversion_steps=1, cache_dir=str(tmp_path)))


def cross_attention_modules(unet):
    return [n for n in unet.attn_processors if n.endswith(".attn2.processor")]


@pytest.mark.parametrize("name", ["null", "text-caption", "coop", "orca"])
def test_attention_is_a_distribution_over_the_77_tokens_at_every_pixel(name, enc, frames, tmp_path):
    cond = condition(name, enc, frames, tmp_path)
    result = cross_attention(enc, cond, frames, keep_scores=True)
    maps = result.maps
    assert maps.shape == (3, 77, 8, 8)  # 64 px -> 8x8 latents, the largest map
    assert (maps >= 0).all()
    assert torch.allclose(maps.sum(1), torch.ones(3, 8, 8), atol=1e-5)
    assert maps.std(1).mean() > 0, "tokens get different maps"
    assert result.scores is not None and not torch.allclose(result.scores.sum(1), torch.ones(3, 8, 8))
    # Only the blocks the truncated forward runs (d+m: down_blocks 0-2 and mid) are captured.
    ran = [n[: -len(".processor")] for n in cross_attention_modules(enc.unet) if n.startswith(("down_blocks", "mid_block"))]
    assert result.modules == ran and not any(m.startswith("up_blocks") for m in result.modules)
    assert len(result.labels) == 77


def test_processors_are_restored_and_capture_does_not_change_features(enc, frames, tmp_path):
    cond = condition("text-simple", enc, frames, tmp_path)
    before = dict(enc.unet.attn_processors)
    latents = enc.prepare(frames)
    ctx = cond(None, len(frames))
    plain = enc.features(latents, ctx)
    store = AttentionStore(tuple(latents.shape[-2:]))
    with capture_cross_attention(enc.unet, store):
        during = dict(enc.unet.attn_processors)
        captured = enc.features(latents, ctx)
    assert all(during[n] is not before[n] for n in cross_attention_modules(enc.unet))
    assert all(during[n] is before[n] for n in before if not n.endswith(".attn2.processor")), "self-attention untouched"
    after = enc.unet.attn_processors
    assert set(after) == set(before) and all(after[n] is before[n] for n in before)
    assert torch.allclose(plain, captured, atol=1e-4), "the capture processor computes the same attention"
    assert len(store.probs) == 4
    with pytest.raises(RuntimeError):
        with capture_cross_attention(enc.unet, AttentionStore((8, 8))):
            raise RuntimeError("boom")
    assert all(enc.unet.attn_processors[n] is before[n] for n in before), "restored after an error too"


def test_grid_of_a_module_follows_the_unets_ceil_halving():
    store = AttentionStore((7, 7))  # 56 px latents of a 224 px frame: 7 -> 4 -> 2 -> 1
    assert store.grid(49) == (7, 7) and store.grid(16) == (4, 4) and store.grid(4) == (2, 2)
    with pytest.raises(RuntimeError):
        store.grid(9)


def test_rows_name_bos_eos_prompts_and_words(enc, frames, tmp_path):
    orca = cross_attention(enc, condition("orca", enc, frames, tmp_path), frames)
    rows = default_rows(orca)
    assert [r[0] for r in rows[:3]] == ["<bos>", "<eos>", "p_t"] and rows[2][1] == [1, 2, 3, 4]
    assert [r[0].startswith("p_v^") for r in rows[3:]] == [True, True]
    assert [r[0] for r in default_rows(orca, visual_tokens=[1, 16])][3:] == ["p_v^1", "p_v^16"]
    with pytest.raises(UserError):
        default_rows(orca, visual_tokens=[17])
    coop = cross_attention(enc, condition("coop", enc, frames, tmp_path), frames)
    assert [r[0] for r in default_rows(coop)] == ["<bos>", "<eos>", "[V]x4", "button", "press"]
    text = cross_attention(enc, condition("text-caption", enc, frames, tmp_path), frames)
    labels = [r[0] for r in default_rows(text, words=["button", "press"])]
    assert labels == ["<bos>", "<eos>", "button", "press"]
    assert "the" not in [r[0] for r in default_rows(text)]
    assert label_groups(["<bos>", "<eos>"] + ["<pad>"] * 75) == {"bos": [0], "eos": [1], "learned": [], "words": []}


def test_figure_is_a_png(enc, frames, tmp_path):
    result = cross_attention(enc, condition("coop", enc, frames, tmp_path), frames)
    path = attention_figure(frames, result, default_rows(result), tmp_path / "fig.png", times=[0, 10, 20], title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_checkpoint_is_found_from_a_record(tmp_path):
    ck = tmp_path / "results" / "checkpoints" / "tiny" / "metaworld" / "hammer" / "orca" / "seed0.pt"
    ck.parent.mkdir(parents=True)
    ck.write_bytes(b"x")
    record = tmp_path / "results" / "runs" / "tiny" / "metaworld" / "hammer" / "orca" / "seed0.json"
    assert checkpoint_for(record) == ck and checkpoint_for(ck) == ck
    with pytest.raises(UserError):
        checkpoint_for(tmp_path / "missing.pt")


@pytest.mark.slow
def test_command_draws_a_run_checkpoint_with_its_trained_condition(tmp_path):
    """`bench attention --run CKPT`: the checkpoint layout bench.runner writes; the condition's trained
    state is loaded (here a task prompt set to a recognisable value)."""
    from bench.build import build_condition, build_encoder, resolve_run
    from bench.cli import main
    from bench.io import save_torch

    cfg = resolve_run("button-press-topdown", "orca", 0, "tiny")
    encoder = build_encoder(cfg)
    cond = build_condition(cfg, encoder, lambda: None)
    with torch.no_grad():
        cond.task_prompt.fill_(0.5)
    ck = tmp_path / "seed0.pt"
    save_torch(ck, {"config": cfg.to_dict(), "overrides": cfg.overrides(), "task": cfg.task.name,
                    "method": cfg.method.name, "seed": 0, "profile": "tiny", "feature_shape": [64, 2, 2],
                    "action_dim": 4,  # a final checkpoint's keys (bench.checkpoint.FINAL_KEYS); not read here
                    "agent": {f"condition.{k}": v for k, v in cond.state_dict().items()}})
    from bench.attention import load_run

    _, _, _, loaded, trained = load_run(None, None, run=str(ck))
    assert trained and torch.equal(loaded.task_prompt, torch.full_like(loaded.task_prompt, 0.5))
    out = tmp_path / "att.png"
    assert main(["attention", "--run", str(ck), "--columns", "3", "--out", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert main(["attention", "--run", str(ck), "--method", "coop", "--out", str(out)]) == 2  # run is orca
    assert main(["attention", "--task", "button-press-topdown", "--method", "state-oracle", "--out", str(out)]) == 2


@pytest.mark.slow
def test_command_without_a_run_builds_tiny_models(tmp_path):
    from bench.cli import main

    out = tmp_path / "att.png"
    assert main(["attention", "--task", "button-press-topdown", "--method", "text-caption", "--columns", "2",
                 "--words", "button,press", "--out", str(out)]) == 0
    assert out.exists()


@pytest.mark.parametrize("method,option,problem", [
    ("text-caption", {"words": ["nosuchword"]}, "not in the prompt"),
    ("coop", {"visual_tokens": [1]}, "no visual-prompt tokens"),
    ("orca", {"visual_tokens": [99]}, "out of range"),
])
def test_figure_choices_are_refused_before_any_map_is_captured(method, option, problem, tmp_path, monkeypatch):
    import bench.attention as attention

    def no_capture(*a, **k):
        raise AssertionError("maps were captured before the choice was checked")

    monkeypatch.setattr(attention, "cross_attention", no_capture)
    with pytest.raises(UserError, match=problem):
        attention.run_figure("button-press-topdown", method, out=tmp_path / "a.png", **option)
    assert not (tmp_path / "a.png").exists()


def test_an_encoder_without_unet_cross_attention_is_refused_before_it_is_built(monkeypatch):
    import bench.build
    from bench.attention import load_run

    monkeypatch.setattr(bench.build, "build_encoder", lambda *a, **k: pytest.fail("the encoder was built"))
    with pytest.raises(UserError, match="'sd3' has no U-Net cross-attention"):
        load_run("relocate", "sd3")
