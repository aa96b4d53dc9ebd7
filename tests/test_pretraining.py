"""Pretraining: the corpus is reproducible and disjoint from demos and evaluation starts, every recipe lowers
its loss on tiny data and writes what the real loaders read, shipped weights load and match their cards,
and the probe recovers a known linear map."""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import shutil

import numpy as np
import pytest
import torch

from bench.errors import UserError
from bench.provenance import REPO_ROOT


# -- the corpus --------------------------------------------------------------------------------------------
@pytest.fixture
def small_plan(monkeypatch):
    from pretraining import corpus

    monkeypatch.setattr(corpus, "PLAN", {"dmc": (4, 24), "metaworld": (3, 24), "pen": (3, 24), "relocate": (3, 24)})
    return corpus


@pytest.mark.parametrize("task", ["reacher-easy", "drawer-open", "pen"])
def test_corpus_is_reproducible_and_captioned(small_plan, task):
    from bench.registry import TASKS

    spec = TASKS.get(task)
    a = small_plan.build_task_corpus(spec, 32)
    b = small_plan.build_task_corpus(spec, 32)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.states, b.states)
    assert a.captions == b.captions
    assert a.frames.shape[1:] == (32, 32, 3) and a.frames.std() > 1.0  # real renders, not blank
    names = {c[0] for c in a.captions}
    assert names == {spec.prompt_name}
    assert {c[1] for c in a.captions} == {spec.caption}
    assert all(c[2] for c in a.captions), "every frame gets a state phrase"
    # Splits partition the frames, by rollout.
    parts = [a.split(k) for k in ("train", "val", "test")]
    assert sorted(np.concatenate(parts).tolist()) == list(range(len(a.frames)))
    assert not set(a.rollout[parts[0]]) & set(a.rollout[parts[2]])


def test_corpus_seeds_are_disjoint_from_demos_and_evaluation(small_plan):
    from bench.profiles import PROFILES
    from suites.demos import load_demos

    n_max = max(n for n, _ in small_plan.PLAN.values())
    corpus_seeds = set(range(small_plan.CORPUS_SEED, small_plan.CORPUS_SEED + 100))
    for task in small_plan.TASK_NAMES:
        assert not corpus_seeds & {e.seed for e in load_demos(task).episodes}
    for prof in PROFILES.values():
        episodes = max(prof.eval_episodes.values())
        assert not corpus_seeds & set(range(prof.eval_seed, prof.eval_seed + episodes)), prof.name
    assert n_max < 100


def test_state_phrases_follow_the_state():
    from pretraining.captions import MetaWorldPhrases, adroit_phrase

    obs = np.zeros(39, np.float32)
    obs[3] = 1.0
    obs[4:7] = (0.0, 0.7, 0.1)
    drawer = MetaWorldPhrases("drawer-open", obs)
    assert "the gripper is open" in drawer(obs) and "the drawer is closed" in drawer(obs)
    opened = obs.copy()
    opened[3], opened[5] = 0.0, 0.55  # handle pulled 15 cm towards the robot, gripper shut
    assert "the gripper is closed" in drawer(opened) and "the drawer is open" in drawer(opened)
    reloc = np.zeros(39, np.float32)
    reloc[30:33] = 0.5
    assert "far from the ball" in adroit_phrase("relocate", reloc)


def test_tokenizer_folder_matches_open_clip(tmp_path):
    from transformers import CLIPTokenizer

    from bench.registry import TASKS
    from encoders.text import OpenClipBPE
    from pretraining.tokenizer import write_tokenizer

    write_tokenizer(tmp_path)
    hf, oc = CLIPTokenizer.from_pretrained(str(tmp_path)), OpenClipBPE()
    texts = [t.caption for t in TASKS] + [t.prompt_name for t in TASKS] + [
        "walker walk: the walker is upright, standing tall, walking forward", "the gripper is closed, the drawer is open"]
    for t in texts:
        assert hf(t, add_special_tokens=False)["input_ids"] == oc.words(t), t


# -- recipes on tiny data ------------------------------------------------------------------------------------
def toy_pool(n: int = 48, size: int = 64):
    """Frames with a coloured square on the left or the right; captions say which."""
    from pretraining.data import Pool

    g = np.random.default_rng(0)
    frames = np.full((n, size, size, 3), 40, np.uint8)
    caps = []
    for i in range(n):
        side = i % 2
        x0 = 4 + side * (size // 2) + int(g.integers(0, 8))
        y0 = int(g.integers(4, size - 20))
        frames[i, y0:y0 + 16, x0:x0 + 16] = (220, 60 + 100 * side, 40)
        word = "right" if side else "left"
        caps.append([f"square {word}", f"A square sits on the {word}.", f"the square is {word}"])
    return Pool(torch.from_numpy(frames), torch.zeros(n, dtype=torch.long), caps, torch.from_numpy(frames[:8]))


def _first_last(log, key="loss"):
    vals = [r[key] for r in log if key in r]
    return float(np.mean(vals[:2])), float(np.mean(vals[-2:]))


def train_every_recipe(root, pool, steps: int, batch: int, **settings) -> dict:
    """Every recipe for ``steps`` steps on ``pool`` into the weights root ``root`` (sd15 reads clip's text tower,
    theia its teachers), in dependency order -> their summaries.  DINO's multi-crop and SD's VAE take half the batch."""
    from bench.commands.pretrain import order
    from bench.registry import RECIPES

    fast = {"clip-small": dict(steps=steps, batch=batch),
            "sd15-small": dict(steps=steps, batch=batch, vae_steps=steps, vae_batch=batch // 2),
            "vc1-small": dict(steps=steps, batch=batch), "dinov2-small": dict(steps=steps, batch=batch // 2),
            "siglip-small": dict(steps=steps, batch=batch), "theia-small": dict(steps=steps, batch=batch)}
    assert set(fast) == set(RECIPES.names())
    return {name: dataclasses.replace(RECIPES.get(name), **settings, **fast[name]).run(root / name, pool=pool)
            for name in order(list(fast))}


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    """Every recipe run for a few steps on the toy pool into one weights root."""
    root = tmp_path_factory.mktemp("weights")
    return root, train_every_recipe(root, toy_pool(), steps=16, batch=16, warmup=2, lr=2e-3)


def _exported_tensors(folder):
    """Every tensor a recipe wrote under ``folder``, by file and key (a .pth's bytes also hold a random id)."""
    from safetensors.torch import load_file

    out = {}
    for f in sorted(folder.rglob("*.safetensors")):
        out.update({(f.name, k): v for k, v in load_file(str(f)).items()})
    for f in sorted(folder.rglob("*.pth")):
        out.update({(f.name, k): v for k, v in torch.load(f, weights_only=True)["model"].items()})
    return out


def test_a_recipe_run_is_its_seeds(tmp_path, monkeypatch):
    """Two runs of each recipe, started from different global RNG states and without a checkpoint to resume,
    export the same tensors: every module is built and every draw made from the recipe's own seed."""
    from bench.registry import RECIPES

    pool = toy_pool(16)
    for rep in (1, 2):
        monkeypatch.setenv("ORCA_CACHE", str(tmp_path / f"cache{rep}"))
        with torch.random.fork_rng(devices=[]):  # the other tests' global generator is left as it was
            torch.manual_seed(rep)
            train_every_recipe(tmp_path / f"w{rep}", pool, steps=2, batch=8, warmup=1)
    for name in RECIPES.names():
        first, second = _exported_tensors(tmp_path / "w1" / name), _exported_tensors(tmp_path / "w2" / name)
        assert first and first.keys() == second.keys(), name
        differ = [k for k in first if not torch.equal(first[k], second[k])]
        assert not differ, f"{name}: {differ[:3]}"


def test_every_recipe_lowers_its_loss(tiny_weights):
    _, summaries = tiny_weights
    for name, s in summaries.items():
        log = s["log"]
        if name == "sd15-small":
            first, last = _first_last([r for r in log if r["phase"] == "vae"], "l1")
            assert last < first, f"{name} VAE L1 {first} -> {last}"
            log = [r for r in log if r["phase"] == "unet"]
        if name == "dinov2-small":  # its loss chases a moving teacher; the student must match the final one
            m = s["loss_vs_final_teacher"]
            assert m["trained"] < m["initial"], m
            continue
        # siglip-small: its dense losses join for the last 20% (the total jumps there); the sigmoid loss falls.
        first, last = _first_last(log, "sigmoid" if name == "siglip-small" else "loss")
        assert last < first, f"{name}: loss {first} -> {last}"


def test_siglip_dense_losses_join_late_and_mask_only_masked_patches(tiny_weights):
    """SigLIP 2's stage 2: local-to-global and masked-prediction losses appear only from ``dense_from``; the
    mask hook changes the masked patches' tokens, leaves the model unhooked after, and no mask = plain."""
    from transformers import SiglipVisionConfig, SiglipVisionModel

    from pretraining.recipes.siglip import VISION, Dense, Tower

    from bench.registry import RECIPES

    log = tiny_weights[1]["siglip-small"]["log"]
    steps = tiny_weights[1]["siglip-small"]["steps"]
    dense_start = round(RECIPES.get("siglip-small").dense_from * steps)
    assert 0 < dense_start < steps
    # A log entry's "step" counts the steps done: its last step index is step - 1.
    assert all(("masked" in r) == (r["step"] - 1 >= dense_start) for r in log)
    late = [r for r in log if "masked" in r]
    assert late and len(late) < len(log)
    assert all(np.isfinite(r["masked"]) and np.isfinite(r["local_global"]) for r in late)
    torch.manual_seed(0)
    tower = Tower(SiglipVisionModel(SiglipVisionConfig(**VISION, vision_use_head=True)), Dense(VISION["hidden_size"]))
    tower.dense.mask_token.data.normal_()
    x = torch.randn(2, 3, 64, 64)
    mask = torch.zeros(2, 64, dtype=torch.bool)
    mask[0, :32] = True
    with torch.no_grad():
        plain, none, masked = tower(x)[1], tower(x, mask=torch.zeros_like(mask))[1], tower(x, mask=mask)[1]
        after = tower(x)[1]
    assert torch.equal(plain, none) and torch.equal(plain, after)
    assert not torch.allclose(plain[0], masked[0]) and torch.allclose(plain[1], masked[1], atol=1e-6)


def test_siglip_tower_starts_from_pytorch_defaults(tmp_path):
    """siglip-small starts from PyTorch's per-layer defaults (its position table nn.Embedding's N(0, 1)), not
    transformers' SigLIP init (std 1/sqrt(width)), whose patch tokens start nearly parallel: one small step later
    the exported table still has the defaults' scale."""
    from transformers import SiglipVisionModel

    from bench.registry import RECIPES

    recipe = dataclasses.replace(RECIPES.get("siglip-small"), steps=1, batch=8, warmup=1, lr=1e-4)
    recipe.run(tmp_path / "w", pool=toy_pool())
    model = SiglipVisionModel.from_pretrained(str(tmp_path / "w"))
    table = getattr(model, "vision_model", model).embeddings.position_embedding.weight  # transformers 4.x nests it
    assert 0.9 < float(table.detach().std()) < 1.1


def test_recipe_outputs_load_through_the_real_loaders(tiny_weights):
    from bench.build import FROZEN_ENCODER_SEED
    from bench.config import override
    from bench.registry import ENCODERS

    root, _ = tiny_weights
    frames = torch.from_numpy(toy_pool(4).frames.numpy())
    settings = {"sd15": {"weights": str(root / "sd15-small")}, "sd-vae": {"weights": str(root / "sd15-small")},
                "clip": {"weights": str(root / "clip-small")},
                "vc1": {"weights": str(root / "vc1-small" / "vc1_small.pth"), "resize": 64, "crop": 64},
                "dinov2-small": {"weights": str(root / "dinov2-small"), "resize": 64, "crop": 64},
                "siglip": {"weights": str(root / "siglip-small")}, "theia": {"weights": str(root / "theia-small")}}
    for name, s in settings.items():
        enc = override(ENCODERS.get(name), s).build("full", FROZEN_ENCODER_SEED)
        ctx = enc.text.encode_text("") if enc.takes_context else None
        with torch.no_grad():
            out = enc.features(enc.prepare(frames), None if ctx is None else ctx.expand(4, -1, -1))
        assert out.shape[0] == 4 and torch.isfinite(out).all(), name
    sd = override(ENCODERS.get("sd15"), settings["sd15"]).build("full", 0)
    cfg = json.loads((root / "sd15-small" / "vae" / "config.json").read_text())
    assert sd.scaling_factor == pytest.approx(cfg["scaling_factor"]) and sd.scaling_factor != 0.18215


def test_theia_distils_frozen_teachers_on_a_tiny_corpus(small_plan, tmp_path, monkeypatch):
    """Two steps of theia-small on a tiny corpus (the corpus code, a small plan, one task) with the shipped
    teachers: they come from their own loaders, frozen; the checkpoint has Theia's key layout, one translator
    per teacher, and the ``theia`` encoder reads its backbone (translators dropped) with the student's shapes."""
    from safetensors.torch import load_file

    from bench.config import override
    from bench.registry import ENCODERS, RECIPES, TASKS
    from encoders.theia import PREFIX, build_vit
    from pretraining.data import Pool
    from pretraining.recipes.theia import STUDENT, TEACHERS, load_teachers
    from pretraining.weights import WEIGHTS_ROOT as root

    c = small_plan.build_task_corpus(TASKS.get("reacher-easy"), 64)
    idx = c.split("train")
    pool = Pool(torch.from_numpy(c.frames[idx]), torch.zeros(len(idx), dtype=torch.long), [c.captions[i] for i in idx],
                torch.from_numpy(c.frames[c.split("val")]))
    teachers = load_teachers(root)
    assert set(teachers) == set(TEACHERS)
    assert not any(p.requires_grad for t in teachers.values() for p in t.parameters())
    monkeypatch.setenv("ORCA_CACHE", str(tmp_path / "cache"))
    for rec in TEACHERS.values():  # teachers are read from the output folder's siblings
        shutil.copytree(root / rec, tmp_path / "w" / rec)
    out = tmp_path / "w" / "theia-small"
    cfg = dataclasses.replace(RECIPES.get("theia-small"), steps=2, batch=8, warmup=1)
    summary = cfg.run(out, pool=pool)
    assert summary["steps"] == 2 and np.isfinite(summary["final_loss"])
    state = load_file(str(out / "model.safetensors"))
    assert {k[len(PREFIX):] for k in state if k.startswith(PREFIX)} == set(build_vit("full", STUDENT).state_dict())
    assert {k.split(".")[2] for k in state if k.startswith("translator.")} == set(TEACHERS)
    enc = override(ENCODERS.get("theia"), {"weights": str(out)}).build("full", 0)
    assert enc.model.config.hidden_size == STUDENT["hidden_size"] and enc.model.config.image_size == 64
    with torch.no_grad():
        assert enc.features(enc.prepare(pool.frames[:2])).shape == (2, STUDENT["hidden_size"], 8, 8)


def test_shipped_theia_loads_with_the_shapes_of_its_checkpoint():
    """weights/theia-small loads through the theia encoder's real path (card checked, translators dropped), its
    ViT shapes read from the tensors; a state without them falls back to Theia-B/16 for load_strict to judge."""
    from bench.config import override
    from bench.registry import ENCODERS
    from encoders.theia import FULL, arch_from_state, build_vit
    from pretraining.recipes.theia import STUDENT
    from pretraining.weights import WEIGHTS_ROOT

    assert arch_from_state(build_vit("full", STUDENT).state_dict()) == STUDENT
    assert arch_from_state({"unrelated": torch.zeros(1)}) == FULL
    enc = override(ENCODERS.get("theia"), {"weights": str(WEIGHTS_ROOT / "theia-small")}).build("full", 0)
    assert {k: getattr(enc.model.config, k) for k in STUDENT} == STUDENT
    assert "theia-small/model.safetensors@card:" in enc.weights_id()  # carded: caches key on the card
    with torch.no_grad():
        out = enc.features(enc.prepare(torch.from_numpy(toy_pool(2).frames.numpy())))
    assert out.shape == (2, STUDENT["hidden_size"], 8, 8) and torch.isfinite(out).all()


def test_resumed_recipe_equals_uninterrupted(tmp_path, monkeypatch):
    """A run killed right after its step-6 checkpoint and resumed gives the uninterrupted run's weights."""
    from bench.registry import RECIPES
    from pretraining.trainer import Trainer

    cfg = dataclasses.replace(RECIPES.get("vc1-small"), steps=12, batch=8, warmup=2)
    pool = toy_pool()
    monkeypatch.setenv("ORCA_CACHE", str(tmp_path / "cache-a"))
    cfg.run(tmp_path / "a" / "vc1-small", pool=pool)

    class Killed(Exception):
        pass

    orig_run, orig_save = Trainer.run, Trainer.save

    def run_with_checkpoint_every_6(self, *a, **k):
        self.ckpt_every = 6
        return orig_run(self, *a, **k)

    def save_then_die(self):
        orig_save(self)
        if self.step == 6:
            raise Killed

    monkeypatch.setenv("ORCA_CACHE", str(tmp_path / "cache-b"))
    monkeypatch.setattr(Trainer, "run", run_with_checkpoint_every_6)
    monkeypatch.setattr(Trainer, "save", save_then_die)
    with pytest.raises(Killed):
        cfg.run(tmp_path / "b" / "vc1-small", pool=pool)
    assert not (tmp_path / "b" / "vc1-small" / "vc1_small.pth").exists()
    monkeypatch.setattr(Trainer, "run", orig_run)
    monkeypatch.setattr(Trainer, "save", orig_save)
    cfg.run(tmp_path / "b" / "vc1-small", pool=pool)  # resumes at step 6
    a = torch.load(tmp_path / "a" / "vc1-small" / "vc1_small.pth", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "vc1-small" / "vc1_small.pth", weights_only=True)["model"]
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


# -- shipped weights ----------------------------------------------------------------------------------------
SHIPPED = ["clip-small", "sd15-small", "vc1-small", "dinov2-small", "siglip-small", "theia-small"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_weights_match_their_cards(name):
    from pretraining.weights import WEIGHTS_ROOT, verify_folder

    folder = WEIGHTS_ROOT / name
    assert (folder / "card.json").is_file(), f"weights/{name} is not committed: run `bench pretrain {name}`"
    verify_folder(folder)
    card = json.loads((folder / "card.json").read_text())
    assert card["files"] and card["recipe"]["name"] == name and card["summary"]


def test_shipped_weights_size_budget():
    from pretraining.weights import WEIGHTS_ROOT

    total = sum(p.stat().st_size for p in WEIGHTS_ROOT.rglob("*") if p.is_file())
    assert total <= 50 * 2 ** 20, f"weights/ holds {total / 2 ** 20:.1f} MiB"


def test_corrupted_weights_name_the_file_and_the_fix(tmp_path):
    from bench.config import override
    from bench.registry import ENCODERS
    from pretraining.weights import WEIGHTS_ROOT

    copy = tmp_path / "dinov2-small"
    shutil.copytree(WEIGHTS_ROOT / "dinov2-small", copy)
    with open(copy / "model.safetensors", "r+b") as f:
        f.seek(200)
        f.write(b"\x00" * 16)
    cfg = override(ENCODERS.get("dinov2-small"), {"weights": str(copy)})
    with pytest.raises(UserError) as e:
        cfg.build("full", 0)
    assert "model.safetensors" in e.value.problem and "bench pretrain dinov2-small" in e.value.fix
    (copy / "model.safetensors").unlink()
    with pytest.raises(UserError) as e:
        cfg.build("full", 0)
    assert "model.safetensors" in str(e.value.problem)


def test_small_profile_resolves_to_shipped_weights():
    from bench.build import resolve_run

    cfg = resolve_run("pen", "orca", 0, "small")
    assert cfg.encoder.weights == "weights/sd15-small"  # relative: the same record on every clone
    from pathlib import Path

    assert Path(cfg.encoder.weights_setting()).resolve() == REPO_ROOT / "weights" / "sd15-small"
    assert cfg.overrides() == {}


# -- the probe ----------------------------------------------------------------------------------------------
def test_probe_recovers_a_known_linear_map():
    from bench.probe import probe_scores

    g = np.random.default_rng(0)
    w = g.normal(size=(40, 5))
    x = {k: g.normal(size=(n, 40)) for k, n in (("train", 300), ("val", 100), ("test", 100))}
    y = {k: v @ w + 0.05 * g.normal(size=(len(v), 5)) for k, v in x.items()}
    assert probe_scores(x, y)["r2"] > 0.98
    noise = {k: g.normal(size=(len(v), 5)) for k, v in x.items()}
    assert probe_scores(x, noise)["r2"] < 0.05


def test_random_twin_differs_but_keeps_shapes():
    from bench.probe import randomize
    from pretraining.recipes.mae import build_encoder

    a = build_encoder()
    before = {k: v.clone() for k, v in a.state_dict().items()}
    randomize(a, 0)
    after = a.state_dict()
    assert before.keys() == after.keys()
    assert all(before[k].shape == after[k].shape for k in before)
    assert not torch.equal(before["pos_embed"], after["pos_embed"])
    assert not torch.equal(before["blocks.0.attn.qkv.weight"], after["blocks.0.attn.qkv.weight"])


def test_a_resume_point_of_other_settings_or_code_is_never_resumed(tmp_path, monkeypatch, capsys):
    """Each (settings, pretraining code) has its own resume point: a finished run's checkpoint is not resumed by
    a run of other settings, nor by the same settings under edited recipe code (it would be exported as it is,
    the old code's weights under the new code's card), and the other run's checkpoint is kept."""
    from bench.registry import RECIPES
    from pretraining.recipes import _base

    monkeypatch.setenv("ORCA_CACHE", str(tmp_path / "cache"))
    pool = toy_pool()
    out = tmp_path / "w" / "vc1-small"
    first = dataclasses.replace(RECIPES.get("vc1-small"), steps=4, batch=8, warmup=2)
    first.run(out, pool=pool)
    done = first.workdir(out) / "checkpoint.pt"
    assert done.is_file() and "resuming" not in capsys.readouterr().err
    first.run(out, pool=pool)  # the same settings and code: the finished run is its own
    assert "resuming at step 4/4" in capsys.readouterr().err
    second = dataclasses.replace(first, steps=6, lr=5e-4)  # other settings, same shapes
    second.run(out, pool=pool)
    assert "resuming" not in capsys.readouterr().err and done.is_file()
    monkeypatch.setattr(_base, "code_digest", lambda: "edited recipe code")
    first.run(out, pool=pool)
    assert "resuming" not in capsys.readouterr().err and done.is_file()
    assert first.workdir(out) != done.parent


def test_a_resume_point_is_keyed_on_the_weights_a_recipe_reads(tmp_path):
    """sd15-small reads clip-small's text tower from its sibling folder: retrained text weights (another card)
    are another run."""
    from bench.registry import RECIPES

    cfg = RECIPES.get("sd15-small")
    out = tmp_path / "w" / "sd15-small"
    (tmp_path / "w" / "clip-small").mkdir(parents=True)
    before = cfg.workdir(out)
    (tmp_path / "w" / "clip-small" / "card.json").write_text('{"files": {"a": 1}}')
    first = cfg.workdir(out)
    (tmp_path / "w" / "clip-small" / "card.json").write_text('{"files": {"a": 2}}')
    assert len({before, first, cfg.workdir(out)}) == 3
    assert cfg.workdir(out) == cfg.workdir(out)


def test_an_unreadable_checkpoint_is_set_aside_and_training_starts_over(tmp_path, monkeypatch, capsys):
    from bench.registry import RECIPES

    monkeypatch.setenv("ORCA_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "w" / "vc1-small"
    cfg = dataclasses.replace(RECIPES.get("vc1-small"), steps=4, batch=8, warmup=2)
    ckpt = cfg.workdir(out) / "checkpoint.pt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"truncated")
    cfg.run(out, pool=toy_pool())
    assert "checkpoint unreadable" in capsys.readouterr().err
    assert list(ckpt.parent.glob("checkpoint.corrupt-*.pt")) and (out / "vc1_small.pth").is_file()


def test_seed_spread_names_the_twin_seeds_range():
    from bench.probe import seed_spread

    results = [{"row": "twin", "seed": s, "task": t, "r2": v}
               for s, vals in ((0, (0.2, 0.4)), (1, (0.5, 0.5))) for t, v in zip("ab", vals)]
    assert seed_spread(results, "twin") == " (its 2 seeds' mean R^2: 0.300 to 0.500)"
    assert seed_spread(results[:2], "twin") == ""  # one seed: no spread to show


def test_a_win_over_every_twin_seed_is_counted_apart_from_a_win_over_their_mean():
    from bench.probe import summarise, wins, wins_over_every_seed

    results = [{"row": "twin", "seed": s, "task": t, "r2": v}
               for s, vals in ((0, (0.2, 0.4, 0.1)), (1, (0.5, 0.5, 0.2))) for t, v in zip("abc", vals)]
    results += [{"row": "trained", "seed": 0, "task": t, "r2": v} for t, v in zip("abc", (0.4, 0.6, 0.16))]
    assert wins(summarise(results, list("abc")), "trained", "twin") == (3, 3)  # over the mean: a 0.35, c 0.15
    assert wins_over_every_seed(results, "trained", "twin") == (1, 3)  # only b is over seed 1 as well


def test_probing_a_subset_never_overwrites_the_full_table():
    from bench.commands.probe import output_folder

    full = REPO_ROOT / "results" / "probe"
    assert output_folder(["all"], None) == full
    assert output_folder(["theia"], None) == full / "theia"
    assert output_folder(["clip", "siglip"], None) == full / "clip+siglip"
    assert str(output_folder(["clip"], "/tmp/x")) == "/tmp/x"


def test_pretrain_command_writes_weights_card_and_curve(tmp_path, monkeypatch):
    """`bench pretrain NAME --steps N --out DIR` end to end (on the toy pool): weights, loss curve and a card
    whose checksums verify and whose git commit is the code's before training, not after the weights it
    wrote (retrained shipped weights replace tracked files, which would read as -dirty)."""
    from bench import provenance
    from bench.cli import main
    from pretraining import data
    from pretraining.weights import verify_folder

    monkeypatch.setenv("ORCA_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(data, "train_pool", lambda *a, **k: toy_pool())
    calls = []

    def commit():  # the tree turns dirty once weights are written, as it does when shipped ones are retrained
        calls.append(any((tmp_path / "w").rglob("*.pth")))
        return "c0ffee-dirty" if calls[-1] else "c0ffee"

    monkeypatch.setattr(provenance, "git_commit", commit)
    assert main(["pretrain", "vc1-small", "--steps", "3", "--out", str(tmp_path / "w")]) == 0
    out = tmp_path / "w" / "vc1-small"
    card = json.loads((out / "card.json").read_text())
    assert card["git_commit"] == "c0ffee" and "git commit c0ffee\n" in (out / "MODEL_CARD.md").read_text()
    assert card["summary"]["steps"] == 3 and (out / "loss.png").is_file()
    verify_folder(out)
    # The weights are the result: the finished resume point is gone, so a later run trains rather than re-exports.
    assert not list((tmp_path / "cache" / "pretrain" / "vc1-small").glob("*/checkpoint.pt"))


def changed_siglip_copy(folder):
    """A copy of the shipped siglip-small with its patch filters reordered (other features, same shapes) and no
    card (its checksums no longer hold)."""
    from safetensors.torch import load_file, save_file

    shutil.copytree(REPO_ROOT / "weights" / "siglip-small", folder)
    state = load_file(str(folder / "model.safetensors"))
    key = next(k for k in state if "patch_embedding.weight" in k)
    state[key] = state[key].flip(0).contiguous()
    save_file(state, str(folder / "model.safetensors"), metadata={"format": "pt"})
    (folder / "card.json").unlink()
    return folder


def test_probe_reads_weights_given_on_the_command_line(small_plan, tmp_path, monkeypatch):
    """`bench probe --weights siglip=DIR`: a copy of the shipped weights probes exactly as they do, a changed
    copy differently (its twin, re-initialised, the same), and probe.json names the folder it read."""
    from bench.cli import main

    monkeypatch.setattr(small_plan, "PLAN", {"dmc": (12, 60)})  # enough held-out frames for R^2 above 0

    same, changed = tmp_path / "same", changed_siglip_copy(tmp_path / "changed")
    shutil.copytree(REPO_ROOT / "weights" / "siglip-small", same)
    base = ["probe", "--rows", "siglip", "--task", "reacher-easy", "--seeds", "0"]
    summaries = {}
    for name, extra in (("shipped", []), ("same", ["--weights", f"siglip={same}"]),
                        ("changed", ["--weights", f"siglip={changed}"])):
        assert main([*base, *extra, "--out", str(tmp_path / name)]) == 0
        summaries[name] = json.loads((tmp_path / name / "probe.json").read_text())
    r2 = {n: {row: v["reacher-easy"] for row, v in s["summary"].items()} for n, s in summaries.items()}
    assert r2["same"] == r2["shipped"]
    assert r2["changed"]["SigLIP small"] != r2["shipped"]["SigLIP small"]
    assert r2["changed"]["SigLIP small, random twin"] == r2["shipped"]["SigLIP small, random twin"]
    assert summaries["changed"]["weights"] == {"siglip": str(changed)} and summaries["shipped"]["weights"] == {}
    caption = (tmp_path / "changed" / "probe.md").read_text().splitlines()[0]
    assert caption.endswith(f"Regenerate: `bench probe --task reacher-easy --rows siglip --seeds 0 --out "
                            f"{tmp_path / 'changed'} --weights siglip={changed}`.")


def test_probe_update_reprobes_only_the_named_encoders_rows(small_plan, tmp_path, monkeypatch, capsys):
    """`bench probe --update siglip` after retraining siglip: its rows are measured again, every other row is the
    table's own, in the full command's order, and probe.json says which; a folder without a table, a table made
    with other seeds or more rows, or an encoder no row reads is refused before any work (exit 2, the table
    untouched)."""
    from bench.cli import main

    monkeypatch.setattr(small_plan, "PLAN", {"dmc": (12, 60)})
    changed = changed_siglip_copy(tmp_path / "changed")
    out = tmp_path / "table"
    base = ["probe", "--rows", "siglip,vc1", "--task", "reacher-easy", "--seeds", "0", "--out", str(out)]
    assert main(base) == 0
    read = lambda: list(csv.DictReader(io.StringIO((out / "probe.csv").read_text())))  # noqa: E731
    before, caption = read(), (out / "probe.md").read_text().splitlines()[0]
    assert main([*base, "--update", "siglip", "--weights", f"siglip={changed}"]) == 0
    after = read()
    assert [r["row"] for r in after] == [r["row"] for r in before]
    same = lambda label: [r for r in after if r["row"] == label] == [r for r in before if r["row"] == label]  # noqa: E731
    assert same("VC-1 small") and same("VC-1 small, random twin") and same("SigLIP small, random twin")
    assert not same("SigLIP small")
    meta = json.loads((out / "probe.json").read_text())
    assert meta["updated"]["encoders"] == ["siglip"] and "git_commit" in meta["updated"]["previous"]
    assert "--update" not in (out / "probe.md").read_text().splitlines()[0] and caption.startswith("Held-out")
    capsys.readouterr()
    written = (out / "probe.csv").read_bytes()
    old = tmp_path / "old"  # a table from before probe.json recorded its frame count
    shutil.copytree(out, old)
    (old / "probe.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "train_frames"}))
    for argv, problem in (([*base[:-1], str(tmp_path / "empty"), "--update", "siglip"], "holds no probe table"),
                          ([*base[:-1], str(old), "--update", "siglip"], "does not record its train_frames"),
                          ([*base[:6], "0,1", *base[7:], "--update", "siglip"], "has seeds [0]"),
                          ([*base, "--update", "clip"], "no probed row reads that encoder"),
                          ([base[0], "--rows", "siglip", *base[3:], "--update", "siglip"],
                           "rows this command does not probe: VC-1 small")):
        assert main(argv) == 2
        assert problem in capsys.readouterr().err
    assert (out / "probe.csv").read_bytes() == written


def test_probe_train_frames_picks_how_many_training_frames_fit_the_probe(small_plan, tmp_path, monkeypatch, capsys):
    """`--train-frames N` fits each probe on N frames evenly spaced over the recipes' split, `all` on every one;
    the count is in each CSV row, probe.json and the caption's regenerate line; a bad count is refused first."""
    from bench.cli import main
    from bench.commands.probe import DEFAULTS
    from bench.probe import SPLIT_FRAMES, probe_frames
    from pretraining.corpus import load_task_corpus

    # The CLI's default is written there as text (the command module stays light to import): it must be the probe's.
    assert DEFAULTS["train_frames"] == str(SPLIT_FRAMES["train"])

    monkeypatch.setattr(small_plan, "PLAN", {"dmc": (12, 60)})
    whole = len(load_task_corpus("reacher-easy", 64).split("train"))
    assert len(probe_frames("reacher-easy", 64, None)[0]["train"]) == whole > 40
    frames, targets = probe_frames("reacher-easy", 64, 40)
    assert len(frames["train"]) == len(targets["train"]) == 40
    base = ["probe", "--rows", "siglip", "--task", "reacher-easy", "--seeds", "0"]
    for given, count in (("40", 40), ("all", whole)):
        out = tmp_path / given
        assert main([*base, "--train-frames", given, "--out", str(out)]) == 0
        rows = list(csv.DictReader(io.StringIO((out / "probe.csv").read_text())))
        assert {int(r["train_frames"]) for r in rows} == {count}
        assert json.loads((out / "probe.json").read_text())["train_frames"] == (count if given != "all" else "all")
        assert f"--train-frames {given} --out" in (out / "probe.md").read_text().splitlines()[0]
    capsys.readouterr()
    for bad in ("0", "ten", "5", ""):
        assert main([*base, "--train-frames", bad, "--out", str(tmp_path / "bad")]) == 2
        assert "bad --train-frames" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_a_checkpoint_folder_resolves_to_its_one_checkpoint_and_missing_weights_name_the_recipe(tmp_path):
    """VC-1's weights are a file: `--weights vc1=DIR` from `bench pretrain vc1-small --out` finds the one
    checkpoint in DIR; a folder with none or several, and weights this project makes but lacks, name the fix."""
    from bench.errors import UserError
    from bench.registry import ENCODERS

    vc1 = ENCODERS.get("vc1")
    folder = tmp_path / "vc1-small"
    folder.mkdir()
    with pytest.raises(UserError, match="holds no .pth or .pt checkpoint"):
        dataclasses.replace(vc1, weights=str(folder)).locate()
    (folder / "vc1_small.pth").write_bytes(b"")
    assert dataclasses.replace(vc1, weights=str(folder)).locate() == folder / "vc1_small.pth"
    (folder / "other.pt").write_bytes(b"")
    with pytest.raises(UserError, match="several checkpoints"):
        dataclasses.replace(vc1, weights=str(folder)).locate()
    with pytest.raises(UserError) as e:
        dataclasses.replace(vc1, weights=str(tmp_path / "gone" / "vc1-small" / "vc1_small.pth")).locate()
    assert f"bench pretrain vc1-small --out {tmp_path / 'gone'}" in e.value.fix
    with pytest.raises(UserError) as e:
        dataclasses.replace(vc1, weights=str(REPO_ROOT / "weights" / "vc1-small" / "missing.pth")).locate()
    assert "bench pretrain vc1-small" in e.value.fix and "git checkout -- weights/vc1-small" in e.value.fix
