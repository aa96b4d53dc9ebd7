"""Table A's backbones: SVD (spatio-temporal U-Net, image-embedding condition) and SD 3 (MM-DiT, three text
encoders).  The contract tests (tests/test_encoders.py) cover both through the registry; these check what is
particular to each: where features are read, how the condition enters, full-size counts, the loading paths."""
import dataclasses
import json
import math

import pytest
import torch

from bench.errors import UserError
from bench.registry import ENCODERS


def frames(n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 64, 64, 3), dtype=torch.uint8, generator=g)


def n_params(module) -> float:
    return round(sum(p.numel() for p in module.parameters()) / 1e6, 2)


@pytest.fixture(scope="module")
def svd():
    return ENCODERS.get("svd").build("tiny", 0)


@pytest.fixture(scope="module")
def sd3():
    return ENCODERS.get("sd3").build("tiny", 0)


# -- SVD ----------------------------------------------------------------------------------------------
def test_svd_reads_d_plus_m_and_never_runs_the_up_blocks(svd):
    x = svd.prepare(frames())
    ran = []
    handles = [m.register_forward_hook(lambda *_, i=i: ran.append(i)) for i, m in enumerate(svd.unet.up_blocks)]
    try:
        with torch.no_grad():
            feats = svd.features(x)
            outs = svd.block_outputs(x, layers=("down_1", "down_3", "mid"))
    finally:
        for h in handles:
            h.remove()
    ch = svd.unet.config.block_out_channels
    assert ran == []
    assert feats.shape == (2, ch[1] + 3 * ch[3], 2, 2)  # 64 px -> 8x8 latents -> down_1 at 2x2
    assert outs["down_1"].shape[1:] == (ch[1], 2, 2) and outs["mid"].shape[1:] == (ch[3], 1, 1)


def test_svd_condition_is_the_frames_own_image_embedding_and_latent(svd):
    x = svd.prepare(frames())
    with torch.no_grad():
        inputs = svd.unet_inputs(x)
        posterior = svd.vae.encode(x * 2 - 1).latent_dist
        z = posterior.mean * 0.18215
        emb = svd.image_encoder(pixel_values=(x - torch.tensor([0.48145466, 0.4578275, 0.40821073]).view(1, 3, 1, 1))
                                / torch.tensor([0.26862954, 0.26130258, 0.27577711]).view(1, 3, 1, 1)).image_embeds
    sample = inputs["sample"]
    assert sample.shape == (2, 1, 8, 8, 8)  # one-frame clips, noisy latent + conditioning latent
    torch.testing.assert_close(sample[:, 0, 4:], posterior.mode())  # unscaled, as the pipeline
    sigma = svd.config.sigma
    eps = torch.randn(tuple(z.shape[1:]), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(sample[:, 0, :4], (z + sigma * eps) / math.sqrt(sigma ** 2 + 1))
    torch.testing.assert_close(inputs["encoder_hidden_states"], emb[:, None])
    assert torch.allclose(inputs["timestep"], torch.full((2,), 0.25 * math.log(0.002)))
    assert inputs["added_time_ids"].tolist() == [[6.0, 127.0, 0.0]] * 2  # fps - 1, motion bucket, noise aug
    # The embedding is used: another one changes the features.
    with torch.no_grad():
        plain = svd.features(x)
        svd.image_embeddings = lambda p: torch.zeros(p.shape[0], 1, 32)
        try:
            zeroed = svd.features(x)
        finally:
            del svd.image_embeddings
    assert not torch.allclose(plain, zeroed)


def test_svd_full_size_counts_and_map():
    from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    from encoders.svd import IMAGE_FULL_CONFIG, UNET_FULL_CONFIG, VAE_FULL_CONFIG, SVDEncoder

    with torch.device("meta"):
        unet = UNetSpatioTemporalConditionModel(**UNET_FULL_CONFIG)
        vae = AutoencoderKLTemporalDecoder(**VAE_FULL_CONFIG)
        image = CLIPVisionModelWithProjection(CLIPVisionConfig(**IMAGE_FULL_CONFIG))
        unet.to("meta")  # AlphaBlender's mix_factor is built from torch.Tensor([...]), on the CPU even here
        enc = SVDEncoder(ENCODERS.get("svd"), vae, unet, image, "meta")
        feats = enc.features(torch.zeros(1, 3, 256, 256))
    assert tuple(feats.shape) == (1, 4480, 8, 8)  # SD 1.5's d+m geometry, as the paper's layer choice
    assert n_params(unet) == 1524.62 and n_params(image) == 632.08
    assert round((sum(p.numel() for p in vae.encoder.parameters()) + vae.quant_conv.weight.numel()
                  + vae.quant_conv.bias.numel()) / 1e6, 2) == 34.16


def test_svd_hf_layout_loads_through_the_full_path(svd, tmp_path):
    svd.unet.save_pretrained(tmp_path / "unet", variant="fp16")  # only the fp16-named file, as some repos ship
    svd.vae.save_pretrained(tmp_path / "vae")
    svd.image_encoder.save_pretrained(tmp_path / "image_encoder")
    cfg = dataclasses.replace(ENCODERS.get("svd"), weights=str(tmp_path))
    enc = cfg.build("full")
    assert enc.weights_id().startswith(str(tmp_path)) and cfg.weights_report()["found"]
    x = frames()
    with torch.no_grad():
        torch.testing.assert_close(enc(x), svd(x))
    assert not any(p.requires_grad for p in enc.parameters())
    (tmp_path / "image_encoder" / "model.safetensors").unlink()
    with pytest.raises(UserError, match="image_encoder/model"):
        cfg.build("full")


def test_svd_config_checks():
    with pytest.raises(UserError, match="down_9"):
        dataclasses.replace(ENCODERS.get("svd"), layers=("down_9",))
    with pytest.raises(UserError, match="sigma"):
        dataclasses.replace(ENCODERS.get("svd"), sigma=0.0)
    assert dataclasses.replace(ENCODERS.get("svd"), layers="mid").layers == ("mid",)


# -- SD 3 ---------------------------------------------------------------------------------------------
def test_sd3_context_packs_clip_t5_and_pooled(sd3):
    text = sd3.text
    with torch.no_grad():
        ctx = text.encode_text("bin picking")
        ids = torch.tensor(text._tokenizers[0]("bin picking"))[None]
        out_l = text.clip_l(input_ids=ids, output_hidden_states=True)
        out_g = text.clip_g(input_ids=ids, output_hidden_states=True)
        t5_ids = torch.tensor(text._tokenizers[2]("bin picking"))[None]
        t5 = text.t5(input_ids=t5_ids).last_hidden_state
    assert ctx.shape == (1, 77 + 256 + 1, 64) and len(text.token_labels("bin picking")) == ctx.shape[1]
    torch.testing.assert_close(ctx[:, :77], torch.cat([out_l.hidden_states[-2], out_g.hidden_states[-2]], -1))
    torch.testing.assert_close(ctx[:, 77:-1], t5)
    torch.testing.assert_close(ctx[:, -1], torch.cat([out_l.text_embeds, out_g.text_embeds], -1))
    assert text.token_labels("bin picking")[:4] == ["<bos>", "bin", "picking", "<eos>"]
    no_t5 = dataclasses.replace(ENCODERS.get("sd3"), t5=False).build("tiny", 0)
    with torch.no_grad():
        c2 = no_t5.text.encode_text("bin picking")
    assert torch.equal(c2[:, 77:-1], torch.zeros_like(c2[:, 77:-1])) and torch.allclose(c2[:, :77], ctx[:, :77])


def test_sd3_features_are_the_last_blocks_image_tokens(sd3):
    """Independent check of the capture and the reshape: the captured map, turned back into tokens and put
    through the model's own output head, is the transformer's output."""
    x = sd3.prepare(frames())
    with torch.no_grad():
        ctx = sd3.text.encode_text("").expand(2, -1, -1)
        feats = sd3.features(x, ctx)
        tr = sd3.transformer
        z = sd3.latents(x)
        t = torch.zeros(2)
        pooled = ctx[:, -1, : sd3.text.pooled_dim]
        out = tr(hidden_states=z, encoder_hidden_states=ctx[:, :-1], pooled_projections=pooled, timestep=t,
                 return_dict=False)[0]
        tokens = feats.flatten(2).transpose(1, 2)
        head = tr.proj_out(tr.norm_out(tokens, tr.time_text_embed(t, pooled)))
        p, c, (h, w) = tr.config.patch_size, tr.out_channels, feats.shape[-2:]
        image = head.reshape(2, h, w, p, p, c).permute(0, 5, 1, 3, 2, 4).reshape(2, c, h * p, w * p)
    assert feats.shape == (2, tr.inner_dim, 4, 4)  # 64 px -> 8x8 latents -> 4x4 patches
    torch.testing.assert_close(image, out, rtol=1e-4, atol=1e-5)
    # The text is attended to: another prompt changes the image tokens.
    with torch.no_grad():
        other = sd3.features(x, sd3.text.encode_text("press the button"))
    assert not torch.allclose(other, feats)
    two = dataclasses.replace(ENCODERS.get("sd3"), blocks=(0, -1)).build("tiny", 0)
    with torch.no_grad():
        both = two.features(x, ctx)
    assert both.shape[1] == 2 * tr.inner_dim and torch.allclose(both[:, tr.inner_dim:], feats)


def test_sd3_per_frame_noise_follows_each_frame_not_its_batch():
    """The paper profile's encoder_defaults give SD 3 per-frame noise, as SD 1.5: each frame's eps is seeded by
    its own latents, so a frame gets the same noise at any batch position, and two frames get different eps."""
    enc = dataclasses.replace(ENCODERS.get("sd3"), noise="per-frame", timestep=500).build("tiny", 0)
    z = enc.latents(enc.prepare(frames()))
    with torch.no_grad():
        both, swapped = enc.noisy_latents(z), enc.noisy_latents(z.flip(0))
    torch.testing.assert_close(swapped.flip(0), both, rtol=0, atol=0)
    eps = (both - 0.5 * z) / 0.5
    assert not torch.allclose(eps[0], eps[1])
    shared = dataclasses.replace(ENCODERS.get("sd3"), noise="shared", timestep=500).build("tiny", 0)
    with torch.no_grad():
        e2 = (shared.noisy_latents(z) - 0.5 * z) / 0.5
    torch.testing.assert_close(e2[0], e2[1])  # shared: one draw for every frame


def test_sd3_refuses_contexts_of_other_text_encoders(sd3):
    x = sd3.prepare(frames())
    with pytest.raises(UserError, match="fixed-prompt condition"):
        sd3.features(x, torch.zeros(2, 77, 64))
    with pytest.raises(UserError, match="out of range"):
        dataclasses.replace(ENCODERS.get("sd3"), blocks=(5,)).build("tiny", 0)
    from bench.build import build_condition, resolve_run

    with pytest.raises(UserError, match="fixed prompts only"):
        build_condition(resolve_run("pen", "sd3+coop", 0, "tiny"), sd3, lambda: None)
    with pytest.raises(UserError, match="block indices"):
        dataclasses.replace(ENCODERS.get("sd3"), blocks="last")


def test_sd3_full_size_counts():
    from diffusers import AutoencoderKL, SD3Transformer2DModel
    from transformers import CLIPTextModelWithProjection, T5Config, T5EncoderModel

    from encoders import sd3 as m

    with torch.device("meta"):
        tr = SD3Transformer2DModel(**m.TRANSFORMER_FULL_CONFIG)
        vae = AutoencoderKL(**m.VAE_FULL_CONFIG)
        clip_l = CLIPTextModelWithProjection(m._clip_config(m.CLIP_L_FULL))
        clip_g = CLIPTextModelWithProjection(m._clip_config(m.CLIP_G_FULL))
        t5 = T5EncoderModel(T5Config(**m.T5_FULL))
    assert (n_params(tr), n_params(vae.encoder), n_params(clip_l), n_params(clip_g), n_params(t5)) == \
        (2028.33, 34.27, 123.65, 694.66, 4762.31)
    from encoders._common import random_full_weights

    with torch.device("meta"), random_full_weights():
        enc = ENCODERS.get("sd3").build("full")
        feats = enc.features(enc.prepare(torch.zeros(1, 256, 256, 3, dtype=torch.uint8)), torch.zeros(1, 334, 4096))
    assert tuple(feats.shape) == (1, 1536, 16, 16)  # the last joint block's image tokens at 256 px


def _write_clip_tokenizer(folder):
    """CLIP's BPE in the Hugging Face tokenizer layout (vocab.json + merges.txt), from open_clip's copy."""
    from open_clip.tokenizer import SimpleTokenizer

    tok = SimpleTokenizer()
    folder.mkdir(parents=True)
    # Hugging Face's names for the special tokens (open_clip calls them <start_of_text>, <end_of_text>)
    names = {"<start_of_text>": "<|startoftext|>", "<end_of_text>": "<|endoftext|>"}
    (folder / "vocab.json").write_text(json.dumps({names.get(k, k): v for k, v in tok.encoder.items()}))
    merges = sorted(tok.bpe_ranks.items(), key=lambda kv: kv[1])
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(f"{a} {b}" for (a, b), _ in merges) + "\n")


def test_sd3_hf_layout_loads_through_the_full_path(tmp_path):
    src = dataclasses.replace(ENCODERS.get("sd3"), t5=False).build("tiny", 0)
    src.transformer.save_pretrained(tmp_path / "transformer")
    src.vae.save_pretrained(tmp_path / "vae")
    src.text.clip_l.save_pretrained(tmp_path / "text_encoder")
    src.text.clip_g.save_pretrained(tmp_path / "text_encoder_2")
    _write_clip_tokenizer(tmp_path / "tokenizer")
    _write_clip_tokenizer(tmp_path / "tokenizer_2")
    cfg = dataclasses.replace(ENCODERS.get("sd3"), weights=str(tmp_path), t5=False)
    enc = cfg.build("full")
    assert enc.weights_id().startswith(str(tmp_path))
    x = frames()
    with torch.no_grad():
        ctx_full, ctx_tiny = enc.text.encode_text("bin picking"), src.text.encode_text("bin picking")
        torch.testing.assert_close(ctx_full, ctx_tiny)
        torch.testing.assert_close(enc.features(enc.prepare(x), ctx_full), src.features(src.prepare(x), ctx_tiny))
    with pytest.raises(UserError, match="text_encoder_3/config.json"):  # T5 is expected unless t5=False
        dataclasses.replace(cfg, t5=True).build("full")
