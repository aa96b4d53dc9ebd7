"""Fine-tuning modes (Table 3): exactly the intended parameters train, LoRA/adapters start as the frozen
encoder, training moves only them, a rebuilt encoder takes the trained state, and the full-size counts
match the paper.  Tiny seeded models on the CPU, except the count test (meta device) and one tiny run."""
import pytest
import torch

from bench import params
from bench.errors import UserError
from bench.registry import ENCODERS, METHODS
from encoders.finetune import ADAPTER_BOTTLENECK, LORA_RANK, AdaptedBlock, LoRALinear, apply_finetune


def frames(n=3, size=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8, generator=g)


def build(name, mode="none", seed=0, init_seed=1):
    enc = ENCODERS.get(name).build("tiny", seed=seed)
    if mode != "none":
        torch.manual_seed(init_seed)
        apply_finetune(enc, mode)
    return enc


def inputs(enc, n=3):
    with torch.no_grad():
        x = enc.prepare(frames(n))
        ctx = enc.text.encode_text("").expand(n, -1, -1) if enc.takes_context else None
    return x, ctx


def trainable(enc):
    return {n: p for n, p in enc.named_parameters() if p.requires_grad}


def sd_attentions(unet):
    """(C_in of to_q, context width of to_k) of every attention in the down and mid blocks."""
    from diffusers.models.attention_processor import Attention

    blocks = [*unet.down_blocks, unet.mid_block]
    return [(m.to_q.in_features, m.to_k.in_features, m.to_out[0].out_features)
            for b in blocks for m in b.modules() if isinstance(m, Attention)]


def lora_params(n_in, n_out):
    r = min(LORA_RANK, min(n_in, n_out) // 4)
    return r * (n_in + n_out)


# -- exactly the intended parameters train ----------------------------------------------------------------
def test_sd_full_trains_down_and_mid_blocks_only():
    enc = build("sd15", "full")
    unet = enc.unet
    expected = sum(p.numel() for b in (*unet.down_blocks, unet.mid_block) for p in b.parameters())
    names = trainable(enc)
    assert sum(p.numel() for p in names.values()) == expected
    assert all(n.startswith(("unet.down_blocks.", "unet.mid_block.")) for n in names)
    assert not any(p.requires_grad for p in (*unet.up_blocks.parameters(), *unet.conv_in.parameters(),
                                             *unet.time_embedding.parameters(), *enc.vae.parameters(),
                                             *enc.text.parameters()))


def test_sd_lora_wraps_q_k_v_out_of_every_attention_in_down_and_mid():
    enc = build("sd15", "lora")
    attns = sd_attentions(build("sd15").unet)
    assert len(attns) == 2 * 4  # tiny: 3 cross-attn down blocks + mid, one transformer each, attn1 + attn2
    expected = 0
    for c_in, k_in, c_out in attns:  # q and out: C -> C; k and v: context (C for attn1, 64 for attn2) -> C
        expected += 2 * lora_params(c_in, c_out) + 2 * lora_params(k_in, c_out)
    names = trainable(enc)
    assert sum(p.numel() for p in names.values()) == expected
    assert all(n.endswith((".down.weight", ".up.weight")) for n in names)
    assert all(".attn1." in n or ".attn2." in n for n in names)
    wrapped = [m for m in enc.unet.modules() if isinstance(m, LoRALinear)]
    assert len(wrapped) == 4 * len(attns)
    assert not any(isinstance(m, LoRALinear) for m in enc.unet.up_blocks.modules())
    assert all(not m.base.weight.requires_grad for m in wrapped)


def test_vc1_full_trains_the_blocks_only():
    enc = build("vc1", "full")
    names = trainable(enc)
    assert sum(p.numel() for p in names.values()) == sum(p.numel() for p in enc.model.blocks.parameters())
    assert all(n.startswith("model.blocks.") for n in names)
    assert not any(p.requires_grad for p in (enc.model.pos_embed, enc.model.cls_token,
                                             *enc.model.patch_embed.parameters(), *enc.model.norm.parameters()))


def test_vc1_adapter_adds_one_bottleneck_after_each_block():
    enc = build("vc1", "adapter")
    dim, depth = enc.model.embed_dim, len(enc.model.blocks)
    width = min(ADAPTER_BOTTLENECK, dim // 2)
    names = trainable(enc)
    assert all(isinstance(b, AdaptedBlock) for b in enc.model.blocks)
    assert sum(p.numel() for p in names.values()) == depth * (2 * dim * width + width + dim)
    assert all(".adapter." in n for n in names)


# -- zero init: the fine-tuned model starts as the frozen one ---------------------------------------------
@pytest.mark.parametrize("name,mode", [("sd15", "lora"), ("vc1", "adapter"), ("sd15", "full"), ("vc1", "full")])
def test_starts_identical_to_the_frozen_encoder(name, mode):
    frozen, tuned = build(name), build(name, mode)
    x, ctx = inputs(frozen)
    with torch.no_grad():
        assert torch.equal(frozen.features(x, ctx), tuned.features(x, ctx))


# -- training moves the trainable parameters only, and lowers a toy loss ----------------------------------
def one_key_attention_parameters(enc, x, ctx) -> set[str]:
    """Parameters of the query and key projections of self-attentions over a single token (the tiny U-Net's
    1x1 mid block): the softmax of one score is 1 whatever q and k are, so their gradient is zero up to rounding
    (Adam moved them on a CPU whose softmax backward left a tiny non-zero; on an AMD EPYC it is exactly 0)."""
    single, hooks = [], []
    for mname, m in enc.named_modules():
        if mname.endswith("attn1"):
            hooks.append(m.register_forward_pre_hook(
                lambda mod, args, mname=mname: single.append(mname) if args and args[0].dim() == 3 and args[0].shape[1] == 1 else None))
    try:
        with torch.no_grad():
            enc.features(x, ctx)
    finally:
        for h in hooks:
            h.remove()
    return {n for n, _ in enc.named_parameters() for a in single if n.startswith((f"{a}.to_q.", f"{a}.to_k."))}


@pytest.mark.parametrize("name,mode", [("sd15", "lora"), ("vc1", "adapter"), ("sd15", "full"), ("vc1", "full")])
def test_steps_change_only_trainable_parameters_and_lower_the_loss(name, mode):
    enc = build(name, mode)
    x, ctx = inputs(enc)
    no_gradient = one_key_attention_parameters(enc, x, ctx)
    with torch.no_grad():
        target = enc.features(x, ctx) + torch.randn_like(enc.features(x, ctx))
    before = {n: p.detach().clone() for n, p in enc.named_parameters()}
    opt = torch.optim.Adam(trainable(enc).values(), lr=1e-3)
    enc.train()
    losses = []
    for _ in range(5):
        loss = (enc.features(x, ctx) - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0], losses
    for n, p in enc.named_parameters():
        if p.requires_grad and n in no_gradient:  # in the graph; zero, or rounding noise, by the CPU
            assert p.grad is not None and p.grad.abs().max() < 1e-6, f"{n}: one key, yet a real gradient"
        elif p.requires_grad:
            assert not torch.equal(p, before[n]), f"trainable {n} did not move"
        else:
            assert torch.equal(p, before[n]) and p.grad is None, f"frozen {n} changed or got a gradient"


@pytest.mark.parametrize("name,mode", [("sd15", "lora"), ("vc1", "adapter")])
def test_trained_state_loads_into_a_rebuilt_encoder(name, mode):
    """What an evaluation worker does: rebuild (another init seed), load the trained tensors, same features."""
    enc = build(name, mode, init_seed=1)
    with torch.no_grad():
        for p in trainable(enc).values():
            p.add_(0.01 * torch.randn_like(p))
    state = {n: p.detach().clone() for n, p in trainable(enc).items()}
    rebuilt = build(name, mode, init_seed=2)
    x, ctx = inputs(enc)
    with torch.no_grad():
        assert not torch.equal(enc.features(x, ctx), rebuilt.features(x, ctx))
        missing, unexpected = rebuilt.load_state_dict(state, strict=False)
        assert not unexpected and set(state) <= {n for n, _ in rebuilt.named_parameters()}
        assert torch.equal(enc.features(x, ctx), rebuilt.features(x, ctx))


def test_init_follows_the_seed():
    a, b, c = (build("vc1", "adapter", init_seed=s) for s in (1, 1, 2))
    wa, wb, wc = (e.model.blocks[0].adapter.down.weight for e in (a, b, c))
    assert torch.equal(wa, wb) and not torch.equal(wa, wc)


# -- invalid pairs -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,mode", [("vc1", "lora"), ("sd15", "adapter"), ("cnn", "full"), ("dinov2-base", "lora")])
def test_mode_that_does_not_fit_the_encoder_is_a_user_error(name, mode):
    if name not in ENCODERS:
        pytest.skip(f"encoder {name} not registered")
    with pytest.raises(UserError) as e:
        apply_finetune(ENCODERS.get(name).build("tiny"), mode)
    assert "sd15: full, lora" in e.value.fix and "vc1: full, adapter" in e.value.fix


def test_unknown_mode_and_double_application_are_user_errors():
    with pytest.raises(UserError, match="unknown fine-tuning mode"):
        apply_finetune(build("vc1"), "prefix")
    enc = build("sd15", "lora")
    with pytest.raises(UserError, match="already has trainable"):
        apply_finetune(enc, "lora")
    assert apply_finetune(build("vc1"), "none") is not None


def test_table3_methods_are_registered_with_their_modes():
    got = {n: (METHODS.get(n).encoder, METHODS.get(n).condition, METHODS.get(n).finetune, METHODS.get(n).label)
           for n in ("vc1-finetune", "vc1-roboadapter", "scr-finetune", "scr-lora")}
    assert got == {
        "vc1-finetune": ("vc1", None, "full", "+ Fine-tuning"),
        "vc1-roboadapter": ("vc1", None, "adapter", "+ RoboAdapter"),
        "scr-finetune": ("sd15", "null", "full", "+ Fine-tuning"),
        "scr-lora": ("sd15", "null", "lora", "+ LoRA"),
    }


# -- full-size counts against the paper (meta device) -----------------------------------------------------
def test_full_size_counts_match_table3():  # ~6 s: SD 1.5 and ViT-L built on the meta device
    # The learnable encoder parameters of each fine-tuning row, counted from the model objects a run builds.
    rows = {"scr_full": "scr-finetune", "scr_lora": "scr-lora", "vc1_full": "vc1-finetune",
            "vc1_adapter": "vc1-roboadapter"}
    ft = {k: params.method_counts(m)["learnable"] for k, m in rows.items()}
    from bench.paper import paper_value

    got = {k: round(v / 1e6, 1) for k, v in ft.items()}
    assert got == {k: paper_value("table3", m, "learnable_params") for k, m in rows.items()}, ft  # results/paper
    assert ft["scr_lora"] == 50 * 91_392  # rank x (per-rank cost of q,k,v,out over the 14 attentions)
    assert ft["vc1_adapter"] == 24 * (2 * 1024 * 366 + 366 + 1024)


# -- one tiny run through the real runner --------------------------------------------------------------------
@pytest.mark.slow
def test_tiny_lora_run_end_to_end(tmp_path):
    from bench.registry import TASKS
    from bench.runner import run_one
    from suites.demos import demo_path

    task = "pen" if "pen" in TASKS and demo_path("pen").exists() else "drawer-open"  # Adroit demos come later
    suite = TASKS.get(task).suite
    over = {"profile.epochs": 1, "profile.eval_every": 1, "profile.eval_episodes": {suite: 1},
            "profile.demos": {suite: 1}, "profile.image_size": 32}
    rec = run_one(task, "scr-lora", 0, "tiny", over, tmp_path)
    assert rec["status"] == "ok", rec.get("error")
    enc = build("sd15", "lora")
    assert rec["train"]["learnable_params"]["encoder"] == sum(p.numel() for p in trainable(enc).values()) > 0
    assert len(rec["evaluations"]) == 1 and len(rec["train"]["loss"]) == 1
