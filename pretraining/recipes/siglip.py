"""siglip-small: SigLIP's pairwise sigmoid loss on corpus (frame, caption) pairs, with SigLIP 2's dense losses.

Image tower: transformers ``SiglipVisionModel`` (the class ``encoders/siglip.py`` loads), 64 px, patch 8, width
128, 4 layers, with its attention-pooling head for training.  Text tower: ``SiglipTextModel`` of width 64 over
CLIP's BPE ids (SigLIP's SentencePiece vocabulary cannot be downloaded here; the tokenizer does not change
the objective).  Loss: -log sigmoid(z_ij * (t <x_i, y_j> + b)), z_ij = +1 for pairs with the same text, -1
otherwise, t and b learned (init 10 and -10 as in SigLIP).  Shipped: the vision tower without its head
(config.json + model.safetensors), the layout ``SiglipVisionModel.from_pretrained`` reads.  The encoder's
features (``last_hidden_state``, post-layernormed patch tokens) are what the probe and the policy read.

The sigmoid loss alone fails the probe (results/probe: mean R^2 0.359 vs 0.389 for the random twin; the
untrained transformers init gives 0.382): it pulls the patch tokens toward the few caption buckets (task,
coarse state words) and away from the joint angles.  Retries of SigLIP 1, none beating the twin: mean-pooled
tokens, 800 steps 0.344; "<name>: <phrase>" captions with crops, 400 steps 0.372 / 0.383 / 0.366 at steps
100 / 200 / 400; no crops and weight decay 1e-4, 250 steps 0.374 / 0.360 at 125 / 250; lr 3e-4 0.365.
SigLIP 2 (Tschannen et al. 2025) met the same weakness of SigLIP's dense features and adds, for the last
20% of its training, two self-distillation losses against an EMA teacher of the image tower:
local-to-global consistency (SILC: the student's local crops predict the teacher's global view, weight 1)
and masked prediction (TIPS: half the student's patch embeddings replaced by a mask token, each masked
patch predicts the teacher's patch from the full view, weight 0.25), both as DINO-style cross-entropies
over prototypes with a centred, sharpened teacher.  SigLIP 2's LocCa captioning decoder is left out: the
captions here are short templates.  ``dense_from=1.0`` is SigLIP 1.  Measured (bench probe --rows siglip
--seeds 0; the twin 0.389): the dense losses from 80% of training 0.375 (6/12 tasks over the twin), from 50%
0.383 (6/12, shipped), from the start 0.364 (3/12).  Better than SigLIP 1's 0.359 but still under the twin,
most on walker-walk and reacher: at 500 steps the sigmoid loss still costs the joint angles.  Neither more
dense weight nor more steps closes it: masked_weight 1.0, 0.374 (5/12); 1000 steps, 0.366 (4/12).  The longer
the sigmoid loss trains, the less of the state the tokens keep.  Nor does SigLIP's own labelling (only a
frame's own caption positive, same-text pairs negatives): 0.382 vs the twin's 0.394 over seeds 0 and 1, 3/12.
Nor SigLIP 2's LocCa decoder (captioning only: a 2-layer causal decoder reading the patch tokens by
cross-attention predicts each frame's "<task>: <state phrase>", weight 1, from the start; its loss falls to
0.09, so the tokens do carry the phrases): 0.378 vs the twin's 0.389 (seed 0), 5/12; reacher rises to 0.295
and walker-walk falls to 0.100: the coarse phrases are learnt in place of the joint angles.
Nor is it the last block alone (the attention-pooling head reads every last-block token, where CLIP's class-token
pooling leaves its last patch tokens outside the loss): probed at every depth (``hidden_states``, seeds 0-2), the
shipped tower falls from 0.391 at its patch embeddings (10/12 over the twins) to 0.382 / 0.373 / 0.371 / 0.375
after blocks 1-4 and 0.383 after the post norm, while its twins stay 0.385-0.398 at every depth: each trained
block drops some of the state.  Nor the starting point (transformers' SigLIP init probes 0.382, the twins' PyTorch
per-layer defaults 0.391): trained from the twins' own init (``bench.probe.randomize``, seed 0), 0.386 vs 0.391
(seeds 0-2), 6/12.  Nor SigLIP's own regime of larger batches (256 pairs x 125 steps, the same samples as 64 x 500,
more negatives a step): 0.361 vs the twins' 0.391 (seeds 0-2), 4/12, walker-walk 0.088.  Nor SigLIP 2's LocCa
referring expressions with the simulator's points for its boxes (each moving body's origin projected through the
task's camera from the frame's stored state, checked against rendered frames; the body's name, through the
text tower, queries the patch tokens in one cross-attention block and names the point as 2 x 32 coordinate
tokens, the crop applied to the points; from the start): 4 bodies a frame at weight 1 (its loss 3.47 -> 2.4),
0.370 vs the twin's 0.389 (seed 0); 8 bodies at weight 4 (loss -> 2.1), 0.360, 4/12, most lost on button-press
(0.710 vs 0.816) and drawer-open (0.621 vs 0.745).  Localising the bodies did not keep the state in the tokens.
Nor a tower trained mostly by the dense losses (both from the start, the sigmoid loss's weight cut to 0.1 / 0.3;
at 0.1 the sigmoid loss still falls to 3.97 by step 350, the shipped run's 3.88): 0.365 (6/12) / 0.357 (3/12) vs
the twin's 0.389 (seed 0), walker-walk 0.083 and reacher 0.133 at 0.1: the self-distillation of SigLIP 2 on these
frames loses the state too, where DINO's own recipe (dinov2-small) gains.  Nor CLIP's class-token pooling in
place of the attention-pooling head (whose loss reaches every last-block token, where a class token's leaves the
last block's patch outputs outside it; CLIP small gains over its twins): a learned token prepended to the patch
embeddings by a forward hook, its post-normed output through a linear map as the image embedding, SigLIP 2's
dense losses on the patch tokens as shipped (sigmoid 4.03 at step 500, 494 s): 0.351 read as shipped, without
the token (SiglipVisionModel has none), and 0.364 with it prepended at probing, vs the twin's 0.389 (seed 0),
5/12 both.  A control, not a recipe: CLIP's InfoNCE (same-text pairs all positives, CLIP's temperature) in place of
the sigmoid loss on this tower, the dense losses as shipped, probes 0.373 (6/12) vs the twin's 0.389: the loss is
not what loses the state here, where the same InfoNCE on open_clip's ViT (clip-small) gains.  Two more controls,
each one change from a recipe above, to separate the tower from the rest: CLIP's InfoNCE alone (no dense losses,
CLIP's 600 steps) on this tower and text tower, 0.354 (3/12), as low as the sigmoid loss alone (0.359); and the
shipped recipe with clip-small's text side in place of SigLIP's text tower (transformers' ``CLIPTextModel`` of
width 64, causal, pooled at <eos>, a linear map to 128), 0.360 (4/12; sigmoid 4.26 at step 500).  With either loss
and either text tower, contrastive training of this image tower loses the state that training open_clip's ViT of
the same width, depth and patch keeps: what differs is the tower (no pre-norm, no class token, the
attention-pooling head whose loss reaches every last-block patch token).
How many frames the probe is fitted on (``bench probe --train-frames``, twins over seeds 0-2): the shipped tower is
under its twins at 100 frames a task (0.292 vs 0.343) and at 300 (0.383 vs 0.391), over them with the whole split
(0.410 vs 0.398, 5/12 tasks), where CLIP and VC-1 small fall under theirs: the contrastive and MAE towers' margins
are inside the twins' spread at every size, and this tower is the one whose features are least sample-efficient.
Run to run: the shipped recipe retrained on an AVX2 AMD EPYC (Zen 3; the shipped weights came from an earlier
machine) gives other weights, which probe 0.368 (3/12) where the shipped ones probe 0.383: float rounding across
CPUs (this recipe's runs on one machine are identical) moves a trained tower's probe by about 0.015, so most
single-run differences between the recipes above are noise. Six more there, each one run, against the seed-0 twin's
0.389 at 300 frames: the EMA teacher exported in place of the student, 0.365 (4/12); a 2-hidden-layer MLP projector
(128-512-512-128, dropped at export) between the pooled embedding and the sigmoid loss, so that the loss's pull
lands on layers the encoder does not read, 0.380 (7/12); captions that name the state the probe asks for (40% of
captions "<task>: " and 4 of the frame's joints at random, each "<joint> lowest / low / middle / high / highest" by
its quintile over the task's training frames), 0.365 (3/12); as a control, dinov2-small's DINO recipe unchanged on
this tower, with no text, 0.396 (7/12): one draw over its twin (from two more seeds, below, it ties), where SigLIP
2's does not reach it; and that self-distillation (2 global + 4 local crops, the EMA teacher on the globals, from the start)
together with the sigmoid loss through the projector: at sigmoid weight 1, 0.374 (8/12, the EMA teacher; walker-walk
0.136, reacher 0.107) and 0.353 (the student; reacher 0.000); at weight 0.3, 0.383 (5/12, teacher) and 0.396 (6/12,
student). The two over the twin's mean, 0.396 each (the control without text, and the student at weight 0.3), are
inside that noise and win 7 and 6 of 12 tasks: no recipe yet makes this tower beat its twin on most tasks by a
margin.  Those two draws, retrained from other seeds there (probed against the three twins' 0.391, seeds 0-2): the
sigmoid loss at weight 0.3 with DINO's self-distillation (SILC's pairing), seeds 1 / 2, 0.374 / 0.387 (4/12 each);
the DINO control without text, seeds 1 / 2, 0.389 (5/12) / 0.383 (7/12).  So no objective tried, with text or
without, trains this tower past its twin over three seeds.  And SimMIM's masked-pixel prediction (half the patch
embeddings replaced by the mask token, a linear head from each last-block token to its patch's per-patch-normalised
pixels, MSE on the masked patches, weight 1, from the start), to make the tokens the encoder is read at keep the
image: with the sigmoid loss alone 0.370, with the shipped recipe 0.362 (4/12 each, seed-0 twin 0.389; walker-walk
0.087 / 0.098, drawer-open 0.673 / 0.675 vs 0.745): predicting pixels costs MetaWorld's object positions as well.
The shipped recipe itself from seeds 1 / 2 there: 0.376 (3/12) / 0.373 (6/12) vs the seed-0 twin's 0.389, with
seed 0's 0.368 a mean of 0.372 over three training seeds, against the twins' 0.391 over three: a deficit of about
0.02, twice the noise of one run.  Nor capacity: at width 192 (6 heads, MLP 768; 7.4 MB, inside the weights
budget) the shipped recipe probes 0.366 vs its own seed-0 twin's 0.381 (6/12), and the DINO control 0.390 vs its
three twins' 0.388 (7/12).
The features' effective rank (RankMe, exp of the entropy of the normalised singular values of the 300 training
frames' pooled features) is lower than the twin's for every trained backbone here, and lowest, relative to its twin,
for this tower (drawer-open 80 vs 173; CLIP small 122 vs 163, DINOv2 small 150 vs 150), but it does not track the
probe (SD-VAE small: 12 vs 38, while winning 11 of 12 tasks), so ``bench probe`` does not report it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from bench.registry import RECIPES
from pretraining.recipes._base import RecipeConfig

VISION = dict(hidden_size=128, intermediate_size=512, num_hidden_layers=4, num_attention_heads=4, patch_size=8,
              image_size=64)
TEXT = dict(vocab_size=49408, hidden_size=64, intermediate_size=256, num_hidden_layers=4, num_attention_heads=4,
            max_position_embeddings=77, projection_size=128)


def sigmoid_loss(img, txt, t, b, same):
    logits = t * img @ txt.t() + b
    z = same.float() * 2 - 1
    return -F.logsigmoid(z * logits).sum(1).mean()


class Dense(nn.Module):
    """SigLIP 2's dense-loss parts: the heads for the global view and for patch tokens, a learned mask token,
    and the teacher outputs' running centres (buffers, so a resumed run restores them)."""

    def __init__(self, d: int):
        super().__init__()
        from pretraining.recipes.dino import PROTOTYPES, DinoHead

        self.global_head, self.patch_head = DinoHead(d), DinoHead(d)
        self.mask_token = nn.Parameter(torch.zeros(d))
        self.register_buffer("global_centre", torch.zeros(1, PROTOTYPES))
        self.register_buffer("patch_centre", torch.zeros(1, PROTOTYPES))


class Tower(nn.Module):
    """The image tower and its dense heads: what the EMA teacher copies."""

    def __init__(self, vision, dense: Dense):
        super().__init__()
        self.vision, self.dense = vision, dense

    def forward(self, x, mask=None, interpolate=False):
        """(pooled, patch tokens); ``mask`` (B, N) bool replaces those patch embeddings by the mask token
        (a forward hook on the patch embedding: the model's own forward runs unchanged)."""
        hook = None
        if mask is not None:
            def swap(_m, _inp, out):  # out: (B, D, g, g) conv output
                flat = out.flatten(2).transpose(1, 2)
                flat = torch.where(mask[..., None], self.dense.mask_token.to(flat.dtype), flat)
                return flat.transpose(1, 2).reshape(out.shape)
            # transformers 5 flattens SiglipVisionModel (no .vision_model); 4.x nests it
            embeddings = getattr(self.vision, "vision_model", self.vision).embeddings
            hook = embeddings.patch_embedding.register_forward_hook(swap)
        try:
            o = self.vision(pixel_values=x, interpolate_pos_encoding=interpolate)
        finally:
            if hook is not None:
                hook.remove()
        return o.pooler_output, o.last_hidden_state


@dataclass(frozen=True)
class SiglipRecipe(RecipeConfig):
    steps: int = 500
    batch: int = 64
    lr: float = 1e-3
    #: Fraction of training after which SigLIP 2's dense losses join (SigLIP 2: 0.8; here 0.5, measured best
    #: of 0.0 / 0.5 / 0.8); 1.0: SigLIP 1.
    dense_from: float = 0.5
    local_global_weight: float = 1.0
    masked_weight: float = 0.25
    mask_ratio: float = 0.5
    local_crops: int = 4
    teacher_temp: float = 0.04
    student_temp: float = 0.1
    teacher_momentum: float = 0.996
    description: ClassVar[str] = ("siglip-small: SigLIP sigmoid pairwise loss on corpus (frame, caption) pairs, "
                                  "SigLIP 2's self-distillation and masked prediction in the second half; "
                                  "SiglipVisionModel 64 px / patch 8, width 128, 4 layers.")

    def run(self, out: Path, pool=None) -> dict:
        import copy

        from transformers import SiglipTextConfig, SiglipTextModel, SiglipVisionConfig, SiglipVisionModel

        from pretraining.data import normalise, random_resized_crop, to_float
        from pretraining.recipes.clip import TextIds, same_text
        from pretraining.recipes.dino import distill, ema_into, teacher_probs
        from pretraining.trainer import Trainer

        pool = self.pool(pool)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            vision = SiglipVisionModel(SiglipVisionConfig(**VISION, vision_use_head=True))
            text = SiglipTextModel(SiglipTextConfig(**TEXT))
            tower = Tower(vision, Dense(VISION["hidden_size"]))
        teacher = copy.deepcopy(tower).requires_grad_(False)
        bias = nn.ParameterDict({"t": nn.Parameter(torch.tensor(math.log(10.0))), "b": nn.Parameter(torch.tensor(-10.0))})
        ids = TextIds()
        tr = Trainer(self.name, {"tower": tower, "text": text, "bias": bias, "teacher": teacher}, self.steps,
                     self.lr, self.seed, self.workdir(out), warmup=self.warmup, identity=self.to_dict())
        dense_start = int(round(self.dense_from * self.steps))
        n_patch = (VISION["image_size"] // VISION["patch_size"]) ** 2
        norm = lambda v: normalise(v, (0.5,) * 3, (0.5,) * 3)  # noqa: E731

        def loss_fn(step, g):
            idx = pool.batch(self.batch, g)
            texts = pool.texts(idx, g)
            frames = to_float(pool.frames[idx])
            x = norm(random_resized_crop(frames, 64, (0.6, 1.0), g))
            pooled, _ = tower(x)
            img = F.normalize(pooled, dim=-1)
            txt = F.normalize(text(input_ids=ids(texts)).pooler_output, dim=-1)
            loss = sigmoid_loss(img, txt, bias["t"].exp(), bias["b"], same_text(texts))
            if step < dense_start:
                return loss, {"sigmoid": loss.detach()}
            if step == dense_start:  # the teacher starts as the student of this step (SigLIP 2's stage 2)
                teacher.load_state_dict(tower.state_dict())
            d = tower.dense
            with torch.no_grad():
                t_pooled, t_patch = teacher(x)
                t_global, t_local = teacher.dense.global_head(t_pooled), teacher.dense.patch_head(t_patch)
            loc = torch.cat([norm(random_resized_crop(frames, 32, (0.1, 0.4), g)) for _ in range(self.local_crops)])
            s_global = d.global_head(tower(loc, interpolate=True)[0])
            lg = distill(teacher_probs(t_global, d.global_centre, self.teacher_temp).repeat(self.local_crops, 1),
                         s_global / self.student_temp)
            mask = torch.rand(self.batch, n_patch, generator=g) < self.mask_ratio
            s_patch = d.patch_head(tower(x, mask=mask)[1])
            mp = distill(teacher_probs(t_local[mask], d.patch_centre, self.teacher_temp),
                         s_patch[mask] / self.student_temp)
            with torch.no_grad():
                d.global_centre.mul_(0.9).add_(t_global.mean(0, keepdim=True), alpha=0.1)
                d.patch_centre.mul_(0.9).add_(t_local.flatten(0, 1).mean(0, keepdim=True), alpha=0.1)
            total = loss + self.local_global_weight * lg + self.masked_weight * mp
            return total, {"sigmoid": loss.detach(), "local_global": lg.detach(), "masked": mp.detach()}

        def ema(step):
            if step < dense_start:
                return
            frac = (step - dense_start) / max(1, self.steps - dense_start)
            # The teacher's buffers (constant position ids, unused centres) need no update.
            ema_into(teacher, tower, 1 - (1 - self.teacher_momentum) * (math.cos(math.pi * frac) + 1) / 2)

        log = tr.run(loss_fn, after_step=ema)
        trained = tr.final("tower").vision
        headless = SiglipVisionModel(SiglipVisionConfig(**VISION, vision_use_head=False))
        state = {k: v for k, v in trained.state_dict().items() if not k.startswith("head.")}
        missing, unexpected = headless.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise RuntimeError(f"siglip export: missing {missing}, unexpected {unexpected}")
        headless.save_pretrained(str(Path(out)), safe_serialization=True)
        return {"steps": self.steps, "final_loss": log[-1]["loss"], "final_sigmoid": log[-1].get("sigmoid"),
                "seconds": round(tr.seconds, 1), "log": log}


RECIPES.register(SiglipRecipe(name="siglip-small"))
