"""Profile-level numerics: ``profile.precision`` (fp32 / bf16 autocast) and ``profile.encoder_defaults``
(the paper profile's per-image SD noise), recorded in the run's config and in the feature-cache key."""
import pytest
import torch

from bench.build import build_condition, build_encoder, resolve_run
from bench.data import encoder_key, frame_features
from bench.precision import autocast
from bench.runner import profile_label


def test_paper_profile_draws_sd_noise_per_image_tiny_shares_one_draw():
    paper = resolve_run("pen", "scr", 0, "paper", check_weights=False)
    tiny = resolve_run("pen", "scr", 0, "tiny")
    assert paper.encoder.noise == "per-frame" and tiny.encoder.noise == "shared"
    # A profile default is the profile's own setting: no override, no label hash; recorded in the config.
    assert paper.overrides() == {} and profile_label(paper) == "paper"
    assert paper.to_dict()["encoder"]["noise"] == "per-frame"
    assert paper.to_dict()["profile"]["encoder_defaults"] == {"noise": "per-frame"}
    shared = resolve_run("pen", "scr", 0, "paper", {"encoder.noise": "shared"}, check_weights=False)
    assert shared.overrides() == {"encoder.noise": "shared"} and profile_label(shared) != "paper"
    # Encoders without the field are left alone.
    assert not hasattr(resolve_run("pen", "vc1", 0, "paper", check_weights=False).encoder, "noise")


def test_precision_is_recorded_and_keys_the_feature_cache():
    fp32 = resolve_run("pen", "scr", 0, "tiny")
    bf16 = resolve_run("pen", "scr", 0, "tiny", {"profile.precision": "bf16"})
    assert fp32.to_dict()["profile"]["precision"] == "fp32" and bf16.to_dict()["profile"]["precision"] == "bf16"
    enc = build_encoder(fp32)
    assert encoder_key(fp32, enc)["precision"] == "fp32" and encoder_key(bf16, enc)["precision"] == "bf16"


def test_bf16_autocast_features_stay_close_to_fp32_and_come_back_float32():
    cfg = resolve_run("pen", "scr", 0, "tiny")
    enc = build_encoder(cfg)
    cond = build_condition(cfg, enc, lambda: torch.zeros(1, 64, 64, 3, dtype=torch.uint8))
    frames = torch.randint(0, 256, (4, 64, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = frame_features(enc, cond, frames)
        with autocast("bf16"):
            low = frame_features(enc, cond, frames)
    assert ref.dtype == torch.float32
    assert not torch.equal(low.float(), ref)  # bf16 did run
    cos = torch.nn.functional.cosine_similarity(low.float().flatten(1), ref.flatten(1))
    assert (cos > 0.99).all(), cos
    with pytest.raises(ValueError):
        autocast("fp16")


def test_agent_features_run_in_the_agents_precision_and_return_float32():
    from bench.build import build_agent

    cfg = resolve_run("pen", "orca", 0, "tiny", {"profile.precision": "bf16"})
    enc = build_encoder(cfg)
    cond = build_condition(cfg, enc, lambda: torch.zeros(1, 64, 64, 3, dtype=torch.uint8))
    frames = torch.zeros(2, 64, 64, 3, dtype=torch.uint8)
    shape = tuple(frame_features(enc, cond, frames[:1]).shape[1:])
    agent = build_agent(cfg, enc, cond, shape, action_dim=3)
    assert agent.precision == "bf16"
    seen = []
    hook = enc.unet.conv_in.register_forward_hook(lambda m, a, out: seen.append(out.dtype))
    feats = agent.features(enc.prepare(frames), cond.prepare(frames))
    hook.remove()
    assert seen == [torch.bfloat16] and feats.dtype == torch.float32
    feats.sum().backward()  # the learnable condition gets float32 gradients through bf16 autocast
    assert cond.task_prompt.grad is not None and cond.task_prompt.grad.dtype == torch.float32


def test_sd_noise_keeps_its_scale_for_bf16_latents():
    """In bf16, 1 - abar_0 (8.5e-4) rounds to 0 or 2^-8: SCR's noise would vanish or double.  z_t is float32."""
    cfg = resolve_run("pen", "scr", 0, "tiny")
    enc = build_encoder(cfg)
    z = torch.randn(2, 4, 8, 8, generator=torch.Generator().manual_seed(0)).to(torch.bfloat16)
    zt = enc.noisy_latents(z)
    assert zt.dtype == torch.float32
    abar = enc.alphas_cumprod[0].double()
    scale = (zt.double() - abar.sqrt() * z.double()) / enc.noise(z.float()).double()
    assert torch.allclose(scale, (1 - abar).sqrt(), rtol=1e-3), scale.mean()
    with autocast("bf16"):
        assert enc.prepare(torch.zeros(1, 64, 64, 3, dtype=torch.uint8)).dtype == torch.float32
