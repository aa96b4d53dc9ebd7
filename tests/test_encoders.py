"""Encoder contract, over every registered encoder, plus the SD 1.5 specifics and the weight-loading paths.

Tiny builds only (seeded random weights); the loading paths are exercised with tiny weights saved in the
official layouts, so ``build("full")`` runs the very code that reads real checkpoints.
"""
import argparse
import dataclasses
import re

import pytest
import torch

from bench.errors import UserError
from bench.registry import ENCODERS
from encoders.base import Encoder, EncoderConfig

PIXEL = [n for n in ENCODERS.names() if type(ENCODERS.get(n)).uses_pixels]
TRAINABLE = {n for n in ENCODERS.names() if not type(ENCODERS.get(n)).frozen}  # trained with the policy
assert "cnn" in TRAINABLE  # the tabula-rasa CNN declares it; a class that lost the flag fails here
#: Encoders with no pretrained weights to find (a new one of this kind is added here).
NO_WEIGHTS = {"cnn", "state"}
FILE_RE = re.compile(r"[\w/.-]+\.(json|pth|bin|safetensors|txt)")


def frames(n=2, size=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8, generator=g)


def run(enc, x):
    with torch.no_grad():
        p = enc.prepare(x)
        ctx = enc.text.encode_text("") if enc.takes_context else None
        return enc.features(p, ctx)


_CACHE = {}


def tiny(name, seed=0):
    if (name, seed) not in _CACHE:
        _CACHE[(name, seed)] = ENCODERS.get(name).build("tiny", seed=seed)
    return _CACHE[(name, seed)]


# -- the contract, for every encoder ------------------------------------------------------------------
@pytest.mark.parametrize("name", PIXEL)
def test_tiny_build_gives_dense_float_maps(name):
    out = run(tiny(name), frames())
    assert out.dim() == 4 and out.shape[0] == 2 and out.dtype == torch.float32, tuple(out.shape)
    assert out.shape[1] >= 1 and out.shape[2] >= 1 and out.shape[3] >= 1
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("name", PIXEL)
def test_same_seed_same_features_and_frames_matter(name):
    x = frames()
    a = run(tiny(name), x)
    b = run(ENCODERS.get(name).build("tiny", seed=0), x)
    assert torch.equal(a, b), "two builds with the same seed differ"
    assert torch.equal(a, run(tiny(name), x)), "two computes differ"
    assert not torch.equal(a[0], a[1]), "different frames gave the same features"


@pytest.mark.parametrize("name", PIXEL)
def test_features_do_not_depend_on_the_batch(name):
    x = frames(3)
    full = run(tiny(name), x)
    one = run(tiny(name), x[1:2])
    torch.testing.assert_close(full[1:2], one, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", ENCODERS.names())
def test_parameters_frozen_except_tabula_rasa(name):
    enc = tiny(name)
    params = list(enc.parameters())
    if name in TRAINABLE:
        assert params and all(p.requires_grad for p in params)
    else:
        assert not any(p.requires_grad for p in params), [n for n, p in enc.named_parameters() if p.requires_grad][:3]


@pytest.mark.parametrize("name", ENCODERS.names())
def test_weights_report_shape(name):
    r = ENCODERS.get(name).weights_report()
    assert r["encoder"] == name and isinstance(r["looks_in"], str) and isinstance(r["found"], bool)
    if not r["found"]:
        assert r.get("problem") and r.get("fix")


@pytest.mark.parametrize("name", [n for n in ENCODERS.names() if n not in NO_WEIGHTS])
def test_missing_weights_raise_user_error_naming_files(name, tmp_path):
    cfg = dataclasses.replace(ENCODERS.get(name), weights=str(tmp_path / "nowhere"))
    with pytest.raises(UserError) as e:
        cfg.build("full")
    assert FILE_RE.search(e.value.fix or "") or FILE_RE.search(e.value.problem), str(e.value)
    assert cfg.weights_env_var() in e.value.fix or "--set encoder.weights" in e.value.fix
    assert cfg.weights_report()["found"] is False
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(UserError) as e:  # a folder without the files: they are named
        dataclasses.replace(cfg, weights=str(empty)).build("full")
    assert FILE_RE.search(str(e.value)), str(e.value)


class _Probe(torch.nn.Module):
    def __init__(self, n: int):
        super().__init__()
        self.lin = torch.nn.Linear(n, n)


@dataclasses.dataclass(frozen=True)
class _TemplateConfig(EncoderConfig):
    """An encoder written with the build template's hooks only."""

    width: int = 4

    def validate(self):
        if self.width < 1:
            raise UserError(f"bad width {self.width}", "use a positive width")

    def build_tiny(self, seed):
        return _Probe(self.width)

    def build_random_full(self, seed):
        return _Probe(2 * self.width)

    def load_full(self):
        if not self.weights:
            raise UserError("no weights", "set encoder.weights")
        return _Probe(3 * self.width), f"loaded:{self.weights}"

    def wrap(self, part, weights_id):
        enc = _TemplateEncoder(self)
        enc.part, enc._weights_id = part, weights_id
        return enc


class _TemplateEncoder(Encoder):
    def features(self, prepared, context=None):
        return prepared


def test_build_template_seeds_picks_weights_and_freezes():
    from encoders._common import random_full_weights

    cfg = _TemplateConfig(name="template-probe")
    rng = torch.random.get_rng_state()
    a, b, other = cfg.build("tiny", seed=3), cfg.build("tiny", seed=3), cfg.build("tiny", seed=4)
    assert torch.equal(torch.random.get_rng_state(), rng), "a seeded build moved the caller's RNG"
    assert a.weights_id() == "tiny-seed3" and other.weights_id() == "tiny-seed4"
    assert torch.equal(a.part.lin.weight, b.part.lin.weight) and not torch.equal(a.part.lin.weight, other.part.lin.weight)
    assert not a.training and not any(p.requires_grad for p in a.parameters())
    rnd = dataclasses.replace(cfg, weights="random").build("full", seed=3)
    assert rnd.weights_id() == "random-full-seed3" and rnd.part.lin.in_features == 8
    with random_full_weights():
        assert cfg.build("full", seed=5).weights_id() == "random-full-seed5"
    loaded = dataclasses.replace(cfg, weights="somewhere").build("full")
    assert loaded.weights_id() == "loaded:somewhere" and loaded.part.lin.in_features == 12 and not loaded.training
    with pytest.raises(UserError, match="no weights"):
        cfg.build("full")
    with pytest.raises(UserError, match="model_size"):
        cfg.build("huge")
    with pytest.raises(UserError, match="bad width"):
        dataclasses.replace(cfg, width=0).build("tiny")


def test_weights_command_lists_every_encoder(capsys):
    from bench.cli import main

    assert main(["weights"]) == 0
    out = capsys.readouterr().out
    for name in ENCODERS.names():
        assert re.search(rf"^{re.escape(name)}\s", out, re.M), name


def test_weights_command_checks_the_weights_a_profile_loads(capsys):
    """`bench weights --profile small`: the backbones shipped in weights/ are found (their cards verified); a
    profile of random models loads none, said before any check."""
    from bench.cli import main

    assert main(["weights", "--profile", "small"]) == 0
    out = capsys.readouterr().out
    for name, where in (("sd15", "weights/sd15-small"), ("clip", "weights/clip-small/"), ("vc1", "weights/vc1-small/"),
                        ("dinov2-small", "weights/dinov2-small"), ("siglip", "weights/siglip-small"),
                        ("theia", "weights/theia-small/")):
        assert re.search(rf"^{re.escape(name)}\s+found\s+{re.escape(where)}", out, re.M), (name, out)
    assert "encoders have the weights profile 'small' loads" in out
    assert main(["weights", "--profile", "tiny"]) == 2
    assert "loads no weights" in capsys.readouterr().err


# -- SD 1.5 -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sd():
    return tiny("sd15")


def sd_inputs(enc, n=2):
    z = enc.prepare(frames(n))
    ctx = enc.text.encode_text("").expand(n, -1, -1)
    return z, ctx


def test_sd_features_bit_identical_between_computes(sd):
    """At one torch thread, as every run computes (``profile.torch_threads``): with two, the CPU GEMM splits the
    rows of the cross-attention's output projection between threads, and on some CPUs (seen on an AMD EPYC) a
    row's last bit then depends on its position in the batch."""
    from bench.runner import torch_threads

    z, ctx = sd_inputs(sd)
    with torch.no_grad(), torch_threads(1):
        a, b = sd.features(z, ctx), sd.features(z.clone(), ctx.clone())
        flipped = sd.features(z.flip(0), ctx)
    assert torch.equal(a, b)
    assert torch.equal(a, flipped.flip(0)), "a frame's features depend on its batch position"


def test_sd_noise_follows_the_ddpm_schedule(sd):
    z, _ = sd_inputs(sd)
    abar = sd.scheduler.alphas_cumprod
    assert abar[0].item() == pytest.approx(1 - 0.00085)
    assert sd.scheduler.betas[-1].item() == pytest.approx(0.012)
    eps = sd.noise(z)
    assert torch.equal(eps[0], eps[1]) and eps.abs().sum() > 0  # "shared": one draw for every frame
    per_frame = dataclasses.replace(sd.config, noise="per-frame").build("tiny")
    e2 = per_frame.noise(z)
    assert not torch.equal(e2[0], e2[1]) and torch.equal(e2, per_frame.noise(z.clone()))
    torch.testing.assert_close(sd.noisy_latents(z), abar[0].float().sqrt() * z + (1 - abar[0].float()).sqrt() * eps)
    t500 = dataclasses.replace(sd.config, timestep=500).build("tiny")
    torch.testing.assert_close(t500.noisy_latents(z),
                               abar[500].float().sqrt() * z + (1 - abar[500].float()).sqrt() * t500.noise(z))
    quiet = dataclasses.replace(sd.config, noise="none").build("tiny")
    assert torch.equal(quiet.noisy_latents(z), abar[0].float().sqrt() * z)


def _count_calls(modules):
    counts = [0] * len(modules)
    handles = []
    for i, m in enumerate(modules):
        def hook(*_, i=i):
            counts[i] += 1
        handles.append(m.register_forward_hook(hook))
    return counts, handles


def test_sd_up_blocks_never_run_unless_asked(sd, monkeypatch):
    monkeypatch.setenv("ORCA_NO_TRACE", "1")  # the eager path (traces: next test)
    z, ctx = sd_inputs(sd)
    unet = sd.unet
    counts, handles = _count_calls([*unet.up_blocks, unet.conv_out, unet.mid_block])
    try:
        with torch.no_grad():
            sd.features(z, ctx)
        assert counts[:-1] == [0] * (len(counts) - 1), counts
        assert counts[-1] == 1, "mid block should have run once"
        with torch.no_grad():
            sd.block_outputs(z, ctx, layers=("mid", "up_0"))
        assert counts[0] == 1 and counts[1:-1] == [0] * (len(counts) - 2), counts
    finally:
        for h in handles:
            h.remove()
    assert not unet._forward_hooks and all(not b._forward_hooks for b in unet.down_blocks), "hooks left behind"


def test_sd_traced_inference_equals_eager_and_skips_the_up_blocks(monkeypatch):
    from encoders.sd15 import _Stage

    enc = ENCODERS.get("sd15").build("tiny", seed=0)  # its own: traces and processors are per instance
    x = frames(3)
    with torch.no_grad():
        monkeypatch.setenv("ORCA_NO_TRACE", "1")
        z_eager = enc.prepare(x)
        ctx = enc.text.encode_text("").expand(3, -1, -1)
        eager = [enc.features(z_eager[:b], ctx[:b]) for b in (1, 3)]
        assert len(enc._traces) == 0
        monkeypatch.setenv("ORCA_NO_TRACE", "0")
        assert torch.equal(enc.prepare(x), z_eager)
        for _ in range(2):  # the first call traces, the second replays
            assert all(torch.equal(enc.features(z_eager[:b], ctx[:b]), e) for b, e in zip((1, 3), eager))
    assert len(enc._traces) == 3  # the VAE at batch 3, the U-Net at batches 1 and 3
    traced = [fn for key, fn in enc._traces._traces.items() if key[0] == "unet"][0]
    convs = sum(n.kind() in ("aten::_convolution", "aten::conv2d") for n in traced.graph.nodes())
    unet = enc.unet
    needed = sum(isinstance(m, torch.nn.Conv2d) for part in (unet.conv_in, *unet.down_blocks, unet.mid_block)
                 for m in part.modules())
    assert 0 < convs <= needed < sum(isinstance(m, torch.nn.Conv2d) for m in unet.modules())
    with torch.enable_grad():  # training never uses a trace: gradients must flow to the context
        c = ctx[:1].detach().clone().requires_grad_(True)
        enc.features(z_eager[:1], c).sum().backward()
        assert c.grad is not None and c.grad.abs().sum() > 0
    assert isinstance(enc._stages["noised_block_features"], _Stage)


def test_sd_traces_step_aside_for_attention_capture_and_fine_tuning():
    from encoders.finetune import apply_finetune

    enc = ENCODERS.get("sd15").build("tiny", seed=0)
    assert enc._default_attention()
    enc.unet.set_attn_processor({k: type(p)() for k, p in enc.unet.attn_processors.items()})
    assert enc._default_attention()  # same processor class: traces stay valid
    from diffusers.models.attention_processor import AttnProcessor

    enc.unet.set_attn_processor(AttnProcessor())
    assert not enc._default_attention()  # another processor (bench attention installs its own): eager
    lora = apply_finetune(ENCODERS.get("sd15").build("tiny", seed=0), "lora")
    with torch.no_grad():
        z = lora.prepare(frames(1))
        lora.features(z, lora.text.encode_text(""))
    assert [k[0] for k in lora._traces._traces] == ["vae"]  # trained U-Net weights are never baked into a trace


def test_sd_gradients_reach_the_context(sd):
    z, ctx = sd_inputs(sd)
    ctx = ctx.detach().clone().requires_grad_(True)
    sd.features(z, ctx).square().mean().backward()
    assert ctx.grad is not None and ctx.grad.abs().sum() > 0
    assert all(p.grad is None for p in sd.parameters()), "frozen SD weights received gradients"


def test_sd_layer_mapping_tiny(sd):
    z, ctx = sd_inputs(sd)
    ch = sd.unet.config.block_out_channels  # (32, 64, 64, 64)
    with torch.no_grad():
        outs = sd.block_outputs(z, ctx, layers=("down_0", "down_1", "down_2", "down_3", "mid", "up_0", "up_3"))
    h = z.shape[-1]
    assert outs["down_0"].shape[1:] == (ch[0], h // 2, h // 2)  # after its downsampler
    assert outs["down_1"].shape[1:] == (ch[1], h // 4, h // 4)
    assert outs["down_3"].shape[1:] == (ch[3], h // 8, h // 8)  # last down block has no downsampler
    assert outs["mid"].shape[1:] == (ch[3], h // 8, h // 8)
    assert outs["up_0"].shape[1:] == (ch[3], h // 4, h // 4)
    assert outs["up_3"].shape[1:] == (ch[0], h, h)
    feats = sd.features(z, ctx)
    assert feats.shape[1] == sd.feature_channels() == ch[1] + 3 * ch[3]
    assert feats.shape[-2:] == outs["down_1"].shape[-2:]  # resized to the largest map


def test_sd_full_size_d_plus_m_is_4480_channels_at_8x8():
    from diffusers import AutoencoderKL, UNet2DConditionModel

    from encoders.sd15 import UNET_FULL_CONFIG, VAE_FULL_CONFIG, SD15Encoder, sd15_schedule

    cfg = ENCODERS.get("sd15")
    with torch.device("meta"):
        enc = SD15Encoder(cfg, AutoencoderKL(**VAE_FULL_CONFIG), UNet2DConditionModel(**UNET_FULL_CONFIG), None,
                          sd15_schedule(), "meta")
        z = torch.zeros(1, 4, 32, 32)  # 256 px frame
        ctx = torch.zeros(1, 77, 768)
    outs = enc.block_outputs(z, ctx)
    assert {k: tuple(v.shape[1:]) for k, v in outs.items()} == {
        "down_1": (640, 8, 8), "down_2": (1280, 4, 4), "down_3": (1280, 4, 4), "mid": (1280, 4, 4)}
    assert tuple(enc.features(z, ctx).shape) == (1, 4480, 8, 8)


def test_sd_ids_and_embeddings_paths_agree(sd):
    text = sd.text
    ids = text.token_ids("bin picking")[None]
    via_embeddings = text.encode_embeddings(text.token_embeddings(ids))
    torch.testing.assert_close(text.encode_ids(ids), via_embeddings)
    reference = text.model(input_ids=ids).last_hidden_state  # transformers' own forward
    torch.testing.assert_close(via_embeddings, reference, rtol=1e-5, atol=1e-5)
    assert via_embeddings.shape == (1, 77, sd.unet.config.cross_attention_dim)


def test_sd_needs_a_context_and_checks_its_config(sd):
    z, _ = sd_inputs(sd)
    with pytest.raises(UserError):
        sd.features(z, None)
    with pytest.raises(UserError, match="down_9"):
        dataclasses.replace(sd.config, layers=("down_9",))
    with pytest.raises(UserError):
        dataclasses.replace(sd.config, timestep=1000)
    assert dataclasses.replace(sd.config, layers=["mid"]).layers == ("mid",)
    assert dataclasses.replace(sd.config, layers="down_1, mid").layers == ("down_1", "mid")


def test_sd_weights_ids_differ_by_seed():
    assert tiny("sd15").weights_id() == "tiny-seed0"
    assert ENCODERS.get("sd15").build("tiny", seed=1).weights_id() == "tiny-seed1"


# -- loading paths with tiny weights in the official layouts ------------------------------------------
def test_vc1_checkpoint_layout_loads_weights_only(tmp_path):
    from encoders._common import load_state_dict_file, load_strict, unwrap
    from encoders.vc1 import build_vit, vc1_state_dict

    src = tiny("vc1")
    state = dict(src.model.state_dict())
    state["mask_token"] = torch.zeros(1, 1, 64)  # MAE extras the official file carries
    state["decoder_embed.weight"] = torch.zeros(8, 64)
    path = tmp_path / "vc1_vitl.pth"
    torch.save({"model": state, "args": argparse.Namespace(lr=1e-3), "epoch": 182}, path)
    model = build_vit("tiny")
    load_strict(model, vc1_state_dict(unwrap(load_state_dict_file(path)), model), str(path), "vc1")
    x = src.prepare(frames())
    with torch.no_grad():
        torch.testing.assert_close(model.forward_features(x), src.model.forward_features(x))


class _NotAllowed:
    pass


def test_checkpoint_with_code_is_refused(tmp_path):
    from encoders._common import load_state_dict_file

    path = tmp_path / "evil.pth"
    torch.save({"model": {}, "obj": _NotAllowed()}, path)
    with pytest.raises(UserError, match="weights-only"):
        load_state_dict_file(path)


def test_clip_checkpoint_visual_prefix(tmp_path):
    from encoders._common import load_strict
    from encoders.clip import build_tower, visual_state_dict

    src = tiny("clip")
    state = {f"visual.{k}": v for k, v in src.visual.state_dict().items()}
    state["token_embedding.weight"] = torch.zeros(3, 4)  # text tower: ignored
    path = tmp_path / "open_clip_pytorch_model.bin"
    torch.save(state, path)
    tower = build_tower("ViT-L-14", "tiny")
    load_strict(tower, visual_state_dict(path), str(path), "clip")
    x = src.prepare(frames())
    with torch.no_grad():
        torch.testing.assert_close(tower(x)[1], src.visual(x)[1])


@pytest.mark.parametrize("name,attr,sub", [("dinov2-base", "model", ""), ("siglip", "model", ""),
                                           ("sd-vae", "vae", "vae")])
def test_hf_folder_loads_through_the_full_path(name, attr, sub, tmp_path):
    src = tiny(name)
    getattr(src, attr).save_pretrained(tmp_path / sub if sub else tmp_path)
    enc = dataclasses.replace(ENCODERS.get(name), weights=str(tmp_path)).build("full")
    assert enc.weights_id() == str(tmp_path)
    # Same pixels into both: a full build prepares at the published input size, a tiny one at 64 px.
    x = src.prepare(frames())
    with torch.no_grad():
        torch.testing.assert_close(enc.features(x), src.features(x))
    assert not any(p.requires_grad for p in enc.parameters())


def test_random_full_weights_are_labelled():
    from encoders._common import random_full_weights

    with torch.device("meta"), random_full_weights():
        enc = ENCODERS.get("vc1").build("full")
    assert enc.weights_id() == "random-full-seed0"
    assert sum(p.numel() for p in enc.parameters()) == 303_301_632
    cfg = dataclasses.replace(ENCODERS.get("vc1"), weights="random")
    assert cfg.weights_report()["found"] and "random" in cfg.weights_report()["looks_in"]


def _write_clip_tokenizer(folder):
    """CLIP's BPE in the Hugging Face tokenizer layout (vocab.json + merges.txt), from open_clip's copy."""
    import json

    from open_clip.tokenizer import SimpleTokenizer

    tok = SimpleTokenizer()
    folder.mkdir(parents=True)
    (folder / "vocab.json").write_text(json.dumps(tok.encoder))
    merges = sorted(tok.bpe_ranks.items(), key=lambda kv: kv[1])
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(f"{a} {b}" for (a, b), _ in merges) + "\n")


def test_sd15_folder_loads_through_the_full_path(tmp_path):
    src = tiny("sd15")
    src.vae.save_pretrained(tmp_path / "vae")
    src.unet.save_pretrained(tmp_path / "unet")
    src.text.model.save_pretrained(tmp_path / "text_encoder")
    _write_clip_tokenizer(tmp_path / "tokenizer")
    enc = dataclasses.replace(ENCODERS.get("sd15"), weights=str(tmp_path)).build("full")
    assert enc.weights_id().startswith(str(tmp_path))
    assert enc.text.token_ids("bin picking").tolist() == src.text.token_ids("bin picking").tolist()
    x = frames()
    torch.testing.assert_close(run(enc, x), run(src, x))
    assert not any(p.requires_grad for p in enc.parameters())
    (tmp_path / "unet" / "diffusion_pytorch_model.safetensors").unlink()
    with pytest.raises(UserError, match="unet/diffusion_pytorch_model"):
        dataclasses.replace(ENCODERS.get("sd15"), weights=str(tmp_path)).build("full")


def test_theia_checkpoint_prefix(tmp_path):
    from safetensors.torch import save_file

    from encoders._common import load_strict
    from encoders.theia import build_vit, theia_state_dict

    src = tiny("theia")
    state = {f"backbone.model.{k}": v.contiguous() for k, v in src.model.state_dict().items()}
    state["translator.translators.dinov2.weight"] = torch.zeros(2, 2)  # distillation heads: dropped
    path = tmp_path / "model.safetensors"
    save_file(state, str(path))
    model = build_vit("tiny")
    load_strict(model, theia_state_dict(path), str(path), "theia")
    x = src.prepare(frames())
    with torch.no_grad():
        torch.testing.assert_close(model(pixel_values=x).last_hidden_state, src.model(pixel_values=x).last_hidden_state)


def test_perf_runs_at_tiny_size_and_names_the_machine():
    from bench.perf import render, run_perf

    res = run_perf(sizes=("tiny",), encoders=("vc1", "cnn"), image_size=64, warmup=0, repeats=1)
    names = {r.name for r in res.rows}
    assert {"vc1", "cnn", "scr", "unet full", "unet down+mid", "vae encoder", "orca"} <= names
    assert all(r.ms > 0 for r in res.rows)
    assert {"SCR / VC-1", "full U-Net / truncated U-Net"} <= set(res.ratios("tiny"))
    text = render(res)
    assert res.machine["cpu"] in text and "SCR / VC-1" in text


def test_perf_command_rejects_bad_sizes():
    from bench.cli import main

    assert main(["perf", "--sizes", "huge"]) == 2


def test_traces_are_for_small_frozen_modules_only():
    from encoders.tracing import TraceGate

    small, big = torch.nn.Linear(4, 4).requires_grad_(False), torch.nn.Linear(4, 4).requires_grad_(False)
    gate_small, gate_big = TraceGate(small), TraceGate(big)
    gate_big.max_parameters = 10  # 20 parameters: too big to be worth a trace
    with torch.no_grad():
        assert gate_small and not gate_big
    assert not gate_small  # autograd on: never
    with torch.no_grad():
        assert not TraceGate(torch.nn.Linear(4, 4))  # trainable weights: never
