"""Pre-softmax attention scores (the paper's Fig. A): equal to q.k/sqrt(d), computed here independently from
the inputs each cross-attention module receives, and drawn from the command line."""
import math

import pytest
import torch

from bench.attention import AttentionStore, capture_cross_attention, shown_maps
from bench.registry import CONDITIONS, ENCODERS, TASKS
from conditions.base import ConditionInputs


@pytest.fixture(scope="module")
def enc():
    return ENCODERS.get("sd15").build("tiny", 0)


def _frames(n=2):
    g = torch.Generator().manual_seed(3)
    return torch.randint(0, 256, (n, 64, 64, 3), dtype=torch.uint8, generator=g)


def _text_condition(enc):
    spec = TASKS.get("button-press-topdown")
    return CONDITIONS.get("text-caption").build(ConditionInputs(
        task_name=spec.name, prompt_name=spec.prompt_name, caption=spec.caption, text=enc.text, encoder=enc,
        frames=_frames, model_size="tiny", seed=0))


def test_pre_softmax_scores_are_q_dot_k_over_sqrt_d(enc):
    frames = _frames()
    cond = _text_condition(enc)
    latents = enc.prepare(frames)
    context = cond(None, len(frames))
    inputs: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    modules = {n: m for n, m in enc.unet.named_modules() if n.endswith(".attn2")}

    def grab(name):
        def hook(module, args, kwargs):  # what the module is called with, before any processor runs
            inputs[name] = (args[0] if args else kwargs["hidden_states"], kwargs["encoder_hidden_states"])
        return hook

    handles = [m.register_forward_pre_hook(grab(n), with_kwargs=True) for n, m in modules.items()]
    store = AttentionStore(tuple(latents.shape[-2:]), keep_scores=True)
    try:
        with torch.no_grad(), capture_cross_attention(enc.unet, store):
            enc.features(latents, context)
    finally:
        for h in handles:
            h.remove()
    assert [n for n, _ in store.scores] == list(inputs) and inputs
    with torch.no_grad():
        for name, got in store.scores:
            attn = modules[name]
            hidden, ctx = inputs[name]
            b, n, _ = hidden.shape
            heads = attn.heads
            q = attn.to_q(hidden).reshape(b, n, heads, -1).transpose(1, 2)  # (B, heads, N, d)
            k = attn.to_k(ctx).reshape(b, ctx.shape[1], heads, -1).transpose(1, 2)
            d = q.shape[-1]
            scores = (q @ k.transpose(-1, -2) / math.sqrt(d)).mean(1)  # (B, N, T), mean over heads
            h, w = got.shape[-2:]
            expected = scores.transpose(1, 2).reshape(b, ctx.shape[1], h, w)
            torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
            # and their softmax over the tokens, per head, is what the processor keeps as probabilities
            probs = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d), dim=-1).mean(1)
            kept = dict(store.probs)[name]
            torch.testing.assert_close(kept, probs.transpose(1, 2).reshape(b, ctx.shape[1], h, w), rtol=1e-4, atol=1e-6)


def test_shown_maps_pick_scores_or_both():
    from bench.attention import AttentionResult

    maps, scores = torch.rand(2, 77, 4, 4), torch.randn(2, 77, 4, 4)
    result = AttentionResult(maps, ["<bos>", "<eos>"] + ["<pad>"] * 75, [], scores)
    rows = [("<bos>", [0]), ("<eos>", [1])]
    same, same_rows = shown_maps(result, rows, "softmax")
    assert same is result and same_rows == rows
    pre, pre_rows = shown_maps(result, rows, "pre-softmax")
    assert torch.equal(pre.maps, scores) and pre_rows == [("<bos> (pre-softmax)", [0]), ("<eos> (pre-softmax)", [1])]
    both, both_rows = shown_maps(result, rows, "both")
    assert both.maps.shape == (2, 154, 4, 4)
    assert [label for label, _ in both_rows] == ["<bos> (softmax)", "<bos> (pre-softmax)", "<eos> (softmax)",
                                                  "<eos> (pre-softmax)"]
    assert torch.equal(both.maps[:, both_rows[1][1][0]], scores[:, 0])
    assert torch.equal(both.maps[:, both_rows[2][1][0]], maps[:, 1])


def test_command_draws_pre_softmax_scores(tmp_path, capsys):
    from PIL import Image

    from bench.cli import main

    out = tmp_path / "figA.png"
    argv = ["attention", "--task", "relocate", "--method", "scr", "--columns", "3", "--scores", "both", "--out", str(out)]
    assert main(argv) == 0
    img = Image.open(out)
    assert img.format == "PNG" and img.size[1] > img.size[0] / 3  # 1 frame row + 4 map rows
    assert main(["attention", "--task", "relocate", "--method", "scr", "--scores", "logits"]) == 2
    assert "--scores" in capsys.readouterr().err
