"""Conditions: the contract over every registered entry, and what each condition claims to do.

Frames are 128 px here: at 64 px the tiny U-Net's down_3 and mid blocks run at 1x1, where GroupNorm
(32 groups of 2 channels) is close to a sign function and the features are not smooth in the context.
"""
import dataclasses

import pytest
import torch
import torch.nn.functional as F

from bench.registry import CONDITIONS, ENCODERS, TASKS
from conditions.base import ConditionInputs

SIZE = 128
TASK = "bin-picking"


@pytest.fixture(scope="module")
def enc():
    return ENCODERS.get("sd15").build("tiny", 0)


@pytest.fixture(scope="module")
def frames():
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (8, SIZE, SIZE, 3), dtype=torch.uint8, generator=g)


def make_inputs(enc, frames, cache_dir, seed=0, steps=2, task=TASK, frames_fn=None):
    spec = TASKS.get(task)
    return ConditionInputs(
        task_name=spec.name, prompt_name=spec.prompt_name, caption=spec.caption, text=enc.text, encoder=enc,
        frames=frames_fn or (lambda: frames), model_size="tiny", seed=seed, textual_inversion_steps=steps,
        cache_dir=str(cache_dir))


def build(name, enc, frames, cache_dir, **kw):
    return CONDITIONS.get(name).build(make_inputs(enc, frames, cache_dir, **kw))


def expected_learnable(cond, prepared, d):
    """What each learnable condition declares it trains, computed from its config alone."""
    c = cond.config
    kind = type(c).__name__
    if kind == "CoOpConfig":
        return {"ctx": c.n_ctx * d}
    if kind == "OrcaConfig":
        out = {"task_prompt": c.n_task_tokens * d} if c.use_task_prompt else {}
        if c.use_visual_prompt:
            cin, k = prepared.shape[1], c.projection_kernel
            for i in range(c.projection_layers):
                out[f"visual_proj.convs.{2 * i}.weight"] = (cin if i == 0 else d) * d * k * k
                out[f"visual_proj.convs.{2 * i}.bias"] = d
        return out
    return None  # a condition this file does not know: the generic checks (non-empty, gradients reach them) hold


@pytest.mark.parametrize("name", CONDITIONS.names())
def test_condition_contract(name, enc, frames, tmp_path):
    cond = build(name, enc, frames, tmp_path)
    d = enc.text.hidden_size
    prepared = cond.prepare(frames[:3])
    ctx = cond(prepared, 3)
    assert ctx.shape == (3, 77, d) and torch.isfinite(ctx).all()
    assert len(cond.token_labels()) == 77 and cond.token_labels()[0] == "<bos>"
    trainable = {n: p.numel() for n, p in cond.named_parameters() if p.requires_grad}
    if type(cond.config).static:
        assert cond.static and trainable == {}
        assert torch.equal(ctx[0], ctx[2]), "a static condition gives one context for every frame"
        assert isinstance(cond.static_key(), dict)
    else:
        assert not cond.static and trainable, "a learnable condition has parameters to learn"
        declared = expected_learnable(cond, prepared, d)
        assert declared is None or trainable == declared
        assert cond.learnable_parameters() == sum(trainable.values())
    assert not any(p.requires_grad for p in enc.parameters()), "conditions must not unfreeze the encoder"
    assert enc.features(enc.prepare(frames[:3]), ctx).dim() == 4
    # The frozen text encoder (or any part of the encoder) is not in the condition's state, under whatever
    # attribute name: checkpoints hold only what the condition learns.
    frozen = {t.data_ptr() for t in enc.state_dict().values()}
    held = [k for k, t in cond.state_dict().items() if t.data_ptr() in frozen]
    assert held == [], f"condition {name!r} holds the encoder's tensors {held[:3]} (keep them out of its submodules)"


def test_text_conditions_use_the_task_words_and_differ_from_null(enc, frames, tmp_path):
    null, simple, caption = (build(n, enc, frames, tmp_path)(None, 1) for n in ("null", "text-simple", "text-caption"))
    for a, b in ((null, simple), (null, caption), (simple, caption)):
        assert not torch.allclose(a, b, atol=1e-4)
    spec = TASKS.get(TASK)
    assert build("text-simple", enc, frames, tmp_path).prompt == spec.prompt_name == "bin picking"
    assert build("text-caption", enc, frames, tmp_path).prompt == spec.caption
    assert torch.allclose(simple, enc.text.encode_text("bin picking"))


def test_coop_is_text_simple_with_learnable_rows_after_bos(enc, frames, tmp_path):
    coop = build("coop", enc, frames, tmp_path)
    n = coop.config.n_ctx
    assert n == 4
    rows = coop.input_embeddings()[0]
    simple = enc.text.token_embeddings(enc.text.token_ids("bin picking"))
    assert torch.equal(rows[0], simple[0])
    assert torch.equal(rows[1 : 1 + n], coop.ctx)
    assert torch.equal(rows[1 + n :], simple[1 : 77 - n]), "words, eos, padding: text-simple's rows shifted by n"
    assert coop.token_labels()[: 1 + n + 3] == ["<bos>", "[V1]", "[V2]", "[V3]", "[V4]", "bin", "picking", "<eos>"]
    assert 0.01 < float(coop.ctx.detach().std()) < 0.03  # std 0.02 init
    # With no learnable rows the embedding path gives exactly text-simple's context.
    zero = dataclasses.replace(CONDITIONS.get("coop"), n_ctx=0).build(make_inputs(enc, frames, tmp_path))
    assert torch.allclose(zero(None, 1), enc.text.encode_text("bin picking"), atol=1e-5)


def test_orca_visual_prompt_follows_the_frame_task_prompt_does_not(enc, frames, tmp_path):
    orca = build("orca", enc, frames, tmp_path)
    n_t, n_v = orca.config.n_task_tokens, orca.config.n_visual_tokens
    prep = orca.prepare(frames[:2])
    rows = orca.input_embeddings(prep, 2)
    assert rows.shape == (2, 77, enc.text.hidden_size)
    assert torch.equal(rows[0, : 1 + n_t], rows[1, : 1 + n_t]), "bos + p_t are shared by all frames"
    assert torch.equal(rows[0, 1 : 1 + n_t], orca.task_prompt)
    vis = slice(1 + n_t, 1 + n_t + n_v)
    assert (rows[0, vis] - rows[1, vis]).abs().amax(-1).min() > 0, "every visual token depends on the frame"
    assert torch.equal(rows[0, 1 + n_t + n_v :], rows[1, 1 + n_t + n_v :])
    ctx = orca(prep, 2)
    assert torch.allclose(ctx[0, : 1 + n_t], ctx[1, : 1 + n_t], atol=1e-6), "causal: bos and p_t see no frame"
    assert not torch.allclose(ctx[0, 1 + n_t :], ctx[1, 1 + n_t :], atol=1e-4)
    # A batch gives each frame the context it gets alone (no leak across the batch).
    assert torch.allclose(orca(prep[1:], 1)[0], ctx[1], atol=1e-5)
    labels = orca.token_labels()
    assert labels[1] == "[T1]" and labels[1 + n_t] == "[P1]" and labels[1 + n_t + n_v] == "<eos>"
    # Ablations: p_t only has no visual input; p_v only has no task prompt.
    pt, pv = build("orca-pt", enc, frames, tmp_path), build("orca-pv", enc, frames, tmp_path)
    assert pt.prepare(frames[:2]) is None and pt.visual_encoder is None
    assert pv.task_prompt is None and pv.prepare(frames[:2]).shape == prep.shape


def test_orca_keeps_its_frozen_visual_encoder_out_of_its_state_but_moves_it(enc, frames, tmp_path):
    orca = build("orca", enc, frames, tmp_path)
    venc = orca.visual_encoder
    assert venc is not None and not any(p.requires_grad for p in venc.parameters())
    assert set(orca.state_dict()) == {"bos", "tail", "task_prompt", *[n for n, _ in orca.visual_proj.named_parameters(prefix="visual_proj")]}
    orca.double()
    assert next(venc.parameters()).dtype == torch.float64
    key = orca.static_key()
    assert key["visual"] == "dinov2-base" and key["weights"] == venc.weights_id()


LEARNABLE = [n for n in CONDITIONS.names() if not type(CONDITIONS.get(n)).static]


@pytest.mark.parametrize("name", LEARNABLE)
def test_gradients_reach_exactly_the_learnable_parameters(name, enc, frames, tmp_path):
    cond = build(name, enc, frames, tmp_path)
    x = frames[:4]
    latents, prepared = enc.prepare(x), cond.prepare(x)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        f0 = enc.features(latents, cond(prepared, 4))
        target = f0 + 0.1 * torch.randn(f0.shape, generator=g)

    def loss():
        return F.mse_loss(enc.features(latents, cond(prepared, 4)), target)

    params = [p for p in cond.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=1e-2)
    losses = []
    for step in range(4):
        opt.zero_grad()
        value = loss()
        value.backward()
        if step == 0:
            for n, p in cond.named_parameters():
                assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reached {n}"
            frozen = [*enc.parameters(), *(cond.visual_encoder.parameters() if getattr(cond, "visual_encoder", None) else [])]
            assert all(p.grad is None for p in frozen), "a frozen parameter got a gradient"
        opt.step()
        losses.append(float(value.detach()))
    assert losses[-1] < losses[0], losses


def test_tadp_prompt_places_the_token_in_the_caption(enc, frames, tmp_path):
    tadp = build("tadp", enc, frames, tmp_path, steps=0)
    spec = TASKS.get(TASK)
    assert spec.caption.endswith("blue bin.")
    # The paper's example (appendix): "... into the empty blue bin in a [S*] style."
    assert tadp.prompt == spec.caption[:-1] + " in a [S*] style."
    assert tadp.prompt.endswith("into the empty blue bin in a [S*] style.")
    labels = tadp.token_labels()
    pos = labels.index("[S*]")
    assert labels[pos - 3 : pos + 4] == ["bin", "in", "a", "[S*]", "style", ".", "<eos>"]
    rows = tadp._prompt.embeddings(enc.text, tadp.token)[0]
    ids = enc.text.token_ids(spec.caption[:-1] + " in a style.")
    plain = enc.text.token_embeddings(ids)
    assert torch.equal(rows[:pos], plain[:pos]) and torch.equal(rows[pos + 1 :], plain[pos:76])
    assert torch.equal(rows[pos], tadp.token)


def test_tadp_textual_inversion_lowers_its_denoising_loss_and_is_cached(enc, frames, tmp_path):
    from conditions.tadp import denoising_loss

    g = torch.Generator().manual_seed(3)
    latents = enc.prepare(frames).repeat(4, 1, 1, 1)  # held-out draws of (t, noise) on the demo frames
    t = torch.randint(0, 1000, (len(latents),), generator=g)
    noise = torch.randn(latents.shape, generator=g)
    untrained = build("tadp", enc, frames, tmp_path, steps=0)
    tadp = build("tadp", enc, frames, tmp_path, steps=16)
    assert not tadp.inversion["cached"] and len(tadp.inversion["losses"]) == 16
    with torch.no_grad():
        before = float(denoising_loss(enc, untrained.context, latents, t, noise))
        after = float(denoising_loss(enc, tadp.context, latents, t, noise))
    assert after < before, (before, after)
    assert not torch.equal(tadp.token, untrained.token)
    # The second build reads the embedding from disk and never asks for frames.
    def no_frames():
        raise AssertionError("a cached S* must not re-run textual inversion")

    again = build("tadp", enc, frames, tmp_path, steps=16, frames_fn=no_frames)
    assert again.inversion["cached"] and torch.equal(again.token, tadp.token)
    assert torch.equal(again.context, tadp.context)
    assert list((tmp_path / "tadp").glob("*.pt")) and list((tmp_path / "tadp").glob("*.json"))
    # S* belongs to the task: another run seed reads the same one; with per_seed it learns its own.
    same = build("tadp", enc, frames, tmp_path, steps=16, seed=1, frames_fn=no_frames)
    assert same.inversion["cached"] and same.static_key() == tadp.static_key()
    import dataclasses

    per_seed = dataclasses.replace(CONDITIONS.get("tadp"), per_seed=True)
    other = per_seed.build(make_inputs(enc, frames, tmp_path, steps=1, seed=1))
    assert other.static_key() != tadp.static_key() and not other.inversion["cached"]
    assert sum(p.numel() for p in tadp.parameters()) == 0


def test_orca_full_size_condition_has_the_papers_10_6M_learnable_parameters():
    """Paper Table F: 10.6M learnable for ORCA; Table F lists VC-1 and SCR with 0, so it counts the
    condition alone (compression and policy excluded).  DINOv2-base and CLIP text are both 768 wide."""
    from conditions.orca import VisualProjection

    c = CONDITIONS.get("orca")
    d = 768
    proj = VisualProjection(768, d, c.n_visual_tokens, c.projection_layers, c.projection_kernel)
    total = c.n_task_tokens * d + sum(p.numel() for p in proj.parameters())
    assert total == 10_621_440 and round(total / 1e6, 1) == 10.6
    assert proj(torch.zeros(2, 768, 16, 16)).shape == (2, 16, d)  # DINOv2-base at 224 px: 16x16 patches


@pytest.mark.parametrize("name", CONDITIONS.names())
def test_registered_conditions_validate(name):
    CONDITIONS.get(name).validate()  # every shipped entry is a working configuration


@pytest.mark.parametrize("method, setting, expect", [
    ("orca", {"condition.n_task_tokens": -1}, "n_task_tokens=-1"),
    ("orca", {"condition.n_visual_tokens": 15}, "not a positive square"),
    ("orca", {"condition.n_visual_tokens": 81}, "do not fit CLIP's 77 positions"),
    ("orca", {"condition.projection_kernel": 0}, "projection_kernel=0"),
    ("orca", {"condition.projection_layers": 0}, "projection_layers=0"),
    ("orca", {"condition.visual_encoder": "nonsense"}, "unknown encoder 'nonsense'"),
    ("orca", {"condition.use_task_prompt": "false", "condition.use_visual_prompt": "false"}, "neither a task nor"),
    ("coop", {"condition.n_ctx": 0}, "n_ctx=0"),
    ("tadp", {"condition.batch_size": 0}, "batch_size=0"),
    ("tadp", {"condition.lr": "nan"}, "lr=nan"),
    ("tadp", {"condition.init_word": "two words"}, "is not one word"),
    ("tadp", {"condition.init_word": "photorealistic"}, "is 2 BPE tokens"),
])
def test_bad_condition_settings_stop_when_the_run_is_resolved(method, setting, expect):
    """Found from the config alone, before any frame is rendered or any record written."""
    from bench.build import resolve_run
    from bench.errors import UserError

    with pytest.raises(UserError, match=expect):
        resolve_run("reacher-easy", method, 0, "tiny", setting, check_weights=False)


def test_a_context_of_the_wrong_shape_is_named_where_the_u_net_would_run_on(enc, frames):
    """The U-Net's cross-attention takes any sequence length, so a condition of a new plugin giving 70 tokens
    would train and be recorded as ok: the first features of a run check the context's shape instead."""
    from bench.data import frame_stages
    from bench.errors import UserError
    from conditions.base import Condition, ConditionConfig

    d = enc.text.hidden_size

    class Fixed(Condition):
        def __init__(self, shape):
            super().__init__(ConditionConfig.__new__(ConditionConfig))
            object.__setattr__(self.config, "name", "mine")
            self.shape = shape

        def forward(self, prepared, batch_size):
            return torch.zeros(*self.shape)

    assert frame_stages(enc, Fixed((1, 77, d)), frames[:2])[2].shape[0] == 2  # one context for the batch: fine
    for shape in ((2, 70, d), (2, 77, d + 1), (77, d), (3, 77, d)):
        with pytest.raises(UserError) as e:
            frame_stages(enc, Fixed(shape), frames[:2])
        assert e.value.problem.startswith(f"condition 'mine' (test_conditions) gave a context of shape {shape} for 2 "
                                          f"frames, where the encoder's text encoder takes (2 or 1, 77, {d})")
