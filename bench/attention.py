"""Cross-attention maps of the frozen SD U-Net, per context token (the paper's Fig. 1 b/c, Fig. 5, Fig. B).

Capture follows diffusers' AttentionStore pattern (attend-and-excite): for one call, every cross-attention
module (``...attn2``) gets a processor that computes attention as diffusers' ``AttnProcessor`` does and
keeps the softmax probabilities (optionally the raw pre-softmax scores) in a shared store; the original
processors are put back afterwards, even on error.  Nothing of diffusers is forked or patched: processors
are its public extension point.

Aggregation: per module, mean over heads -> (B, 77, h, w) at that module's resolution; then every module's
maps are resized bilinearly to one resolution (default: the largest captured, i.e. the latent grid) and
averaged with equal weight.  Bilinear resizing and averaging are convex combinations, so the aggregated
probabilities still sum to 1 over the 77 tokens at every pixel.  Only the modules the encoder actually runs
are captured: with SCR/ORCA's d+m layers that is down_blocks 0-2 and the mid block (the forward stops there).

The figure: frames over time in columns; rows for ``<bos>``, ``<eos>``, the task prompt (its tokens
averaged) and chosen visual-prompt tokens for ORCA, or the words for text conditions; each map is
min-max normalised on its own and overlaid on its frame (jet, alpha 0.5), as attention figures usually are.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import torch
import torch.nn.functional as F

CROSS_ATTENTION_SUFFIX = ".attn2.processor"


class AttentionStore:
    """Per-module cross-attention maps of one capture, already averaged over heads."""

    def __init__(self, latent_hw: tuple[int, int], keep_scores: bool = False):
        self.latent_hw = (int(latent_hw[0]), int(latent_hw[1]))
        self.keep_scores = keep_scores
        self.probs: list[tuple[str, torch.Tensor]] = []  # (module, (B, T, h, w))
        self.scores: list[tuple[str, torch.Tensor]] = []

    def grid(self, n_pixels: int) -> tuple[int, int]:
        """The (h, w) of a module's query grid: the latent grid halved (ceil, as the U-Net's stride-2 convs)."""
        h, w = self.latent_hw
        while h * w > n_pixels and (h > 1 or w > 1):
            h, w = (h + 1) // 2, (w + 1) // 2
        if h * w != n_pixels:
            raise RuntimeError(f"cannot place {n_pixels} queries on a grid derived from latent {self.latent_hw}")
        return h, w

    def add(self, name: str, probs: torch.Tensor, scores: torch.Tensor | None, batch: int) -> None:
        """probs / scores: (B * heads, HW, T) as diffusers computes them."""
        bh, hw, t = probs.shape
        h, w = self.grid(hw)

        def per_token_maps(x: torch.Tensor) -> torch.Tensor:
            x = x.float().reshape(batch, bh // batch, hw, t).mean(1)  # mean over heads
            return x.transpose(1, 2).reshape(batch, t, h, w).detach().cpu()

        self.probs.append((name, per_token_maps(probs)))
        if scores is not None:
            self.scores.append((name, per_token_maps(scores)))

    def aggregate(self, resolution: int | tuple[int, int] | None = None, scores: bool = False,
                  modules: Sequence[str] | None = None) -> torch.Tensor:
        """(B, T, R, R): the chosen modules' maps resized to one resolution and averaged."""
        items = self.scores if scores else self.probs
        if modules is not None:
            items = [(n, m) for n, m in items if any(n.startswith(p) for p in modules)]
        if not items:
            raise RuntimeError("no cross-attention was captured (does the encoder run a cross-attention block?)")
        if resolution is None:
            size = max((tuple(m.shape[-2:]) for _, m in items), key=lambda s: s[0] * s[1])
        else:
            size = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
        out = [m if tuple(m.shape[-2:]) == size else F.interpolate(m, size=size, mode="bilinear", align_corners=False)
               for _, m in items]
        return torch.stack(out).mean(0)

    def modules(self) -> list[str]:
        return [n for n, _ in self.probs]


class CaptureCrossAttnProcessor:
    """diffusers' ``AttnProcessor`` computation, keeping the attention probabilities in ``store``."""

    def __init__(self, store: AttentionStore, name: str):
        self.store = store
        self.name = name

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None,
                 *args, **kwargs):
        residual = hidden_states
        if attn.spatial_norm is not None:
            hidden_states = attn.spatial_norm(hidden_states, temb)
        input_ndim = hidden_states.ndim
        if input_ndim == 4:
            batch_size, channel, height, width = hidden_states.shape
            hidden_states = hidden_states.view(batch_size, channel, height * width).transpose(1, 2)
        batch_size, sequence_length, _ = (
            hidden_states.shape if encoder_hidden_states is None else encoder_hidden_states.shape)
        attention_mask = attn.prepare_attention_mask(attention_mask, sequence_length, batch_size)
        if attn.group_norm is not None:
            hidden_states = attn.group_norm(hidden_states.transpose(1, 2)).transpose(1, 2)

        query = attn.to_q(hidden_states)
        if encoder_hidden_states is None:
            encoder_hidden_states = hidden_states
        elif attn.norm_cross:
            encoder_hidden_states = attn.norm_encoder_hidden_states(encoder_hidden_states)
        key = attn.to_k(encoder_hidden_states)
        value = attn.to_v(encoder_hidden_states)
        query = attn.head_to_batch_dim(query)
        key = attn.head_to_batch_dim(key)
        value = attn.head_to_batch_dim(value)

        probs = attn.get_attention_scores(query, key, attention_mask)
        scores = None
        if self.store.keep_scores:  # the logits before softmax (paper Fig. B), recomputed: diffusers returns probs
            scores = torch.bmm(query.float(), key.float().transpose(-1, -2)) * attn.scale
        self.store.add(self.name, probs, scores, batch_size)

        hidden_states = torch.bmm(probs, value)
        hidden_states = attn.batch_to_head_dim(hidden_states)
        hidden_states = attn.to_out[0](hidden_states)
        hidden_states = attn.to_out[1](hidden_states)
        if input_ndim == 4:
            hidden_states = hidden_states.transpose(-1, -2).reshape(batch_size, channel, height, width)
        if attn.residual_connection:
            hidden_states = hidden_states + residual
        return hidden_states / attn.rescale_output_factor


@contextlib.contextmanager
def capture_cross_attention(unet, store: AttentionStore) -> Iterator[AttentionStore]:
    """Install capture processors on every cross-attention module for the block; restore the originals."""
    original = dict(unet.attn_processors)
    installed = {name: (CaptureCrossAttnProcessor(store, name[: -len(".processor")])
                        if name.endswith(CROSS_ATTENTION_SUFFIX) else proc)
                 for name, proc in original.items()}
    unet.set_attn_processor(installed)  # diffusers pops from the dict it is given: pass copies
    try:
        yield store
    finally:
        unet.set_attn_processor(dict(original))


@dataclass
class AttentionResult:
    maps: torch.Tensor  # (N, 77, R, R) probabilities, aggregated over heads and modules
    labels: list[str]  # one per context position
    modules: list[str]  # the cross-attention modules averaged
    scores: torch.Tensor | None = None  # (N, 77, R, R) pre-softmax logits, when asked for
    groups: dict[str, list[int]] = field(default_factory=dict)


@torch.no_grad()
def cross_attention(encoder, condition, frames: torch.Tensor, resolution: int | None = None,
                    keep_scores: bool = False, chunk: int = 8) -> AttentionResult:
    """Cross-attention of ``encoder``'s U-Net to ``condition``'s context for uint8 frames (N, H, W, 3)."""
    maps, scores, modules = [], [], []
    for i in range(0, len(frames), chunk):
        part = frames[i : i + chunk]
        latents = encoder.prepare(part)
        context = condition(condition.prepare(part), len(part))
        store = AttentionStore(tuple(latents.shape[-2:]), keep_scores)
        with capture_cross_attention(encoder.unet, store):
            encoder.features(latents, context)
        maps.append(store.aggregate(resolution))
        if keep_scores:
            scores.append(store.aggregate(resolution, scores=True))
        modules = store.modules()
    groups = condition_groups(condition)
    return AttentionResult(torch.cat(maps), condition.token_labels(), modules,
                           torch.cat(scores) if keep_scores else None, groups)


# -- which tokens to show --------------------------------------------------------------------------------
SPECIAL = ("<bos>", "<eos>", "<pad>")


def condition_groups(condition) -> dict[str, list[int]]:
    """A condition's own token groups (ORCA's task and visual prompts), else those its labels imply."""
    return condition.token_groups() if hasattr(condition, "token_groups") else label_groups(condition.token_labels())


def label_groups(labels: Sequence[str]) -> dict[str, list[int]]:
    """bos, eos, words and learned tokens ([V1], [S*]) from a condition's labels."""
    eos = labels.index("<eos>") if "<eos>" in labels else len(labels) - 1
    words = [i for i, l in enumerate(labels[:eos]) if l not in SPECIAL]
    learned = [i for i in words if labels[i].startswith("[") and labels[i].endswith("]")]
    return {"bos": [0], "eos": [eos], "learned": learned, "words": [i for i in words if i not in learned]}


STOPWORDS = frozenset("a an the to of and or in on into it its with out at by for from is are must be".split())


def default_rows(result: AttentionResult, visual_tokens: Sequence[int] | None = None, n_visual: int = 2,
                 words: Sequence[str] | None = None, max_words: int = 6) -> list[tuple[str, list[int]]]:
    """Rows of the figure as (label, context positions averaged in that row): bos, eos, the task prompt
    (averaged), visual-prompt tokens (``visual_tokens``, 1-based, or the ``n_visual`` whose maps change
    most over the frames), learned text tokens ([V]x4, [S*]), and ``words`` (default: the first content words)."""
    g, labels = result.groups, result.labels
    check_choices(g, labels, visual_tokens, words)
    rows: list[tuple[str, list[int]]] = [("<bos>", g["bos"]), ("<eos>", g["eos"])]
    if g.get("task"):
        rows.append(("p_t", list(g["task"])))
    if g.get("visual"):
        vis = list(g["visual"])
        if visual_tokens:
            chosen = [vis[k - 1] for k in visual_tokens]
        else:  # the visual tokens whose (normalised) maps change most over the frames
            m = result.maps[:, vis]
            lo, hi = m.amin((-2, -1), keepdim=True), m.amax((-2, -1), keepdim=True)
            order = ((m - lo) / (hi - lo + 1e-8)).std(0).mean((-2, -1)).argsort(descending=True)
            chosen = sorted(vis[int(k)] for k in order[:n_visual])
        rows += [(f"p_v^{vis.index(p) + 1}", [p]) for p in chosen]
    learned = g.get("learned", [])
    for name in sorted({labels[p].rstrip("0123456789]") for p in learned}):  # [V1..V4] -> "[V]x4"; "[S*]"
        pos = [p for p in learned if labels[p].rstrip("0123456789]") == name]
        rows.append((labels[pos[0]] if len(pos) == 1 else f"{name}]x{len(pos)}", pos))
    word_pos = list(g.get("words", []))
    if words:
        rows += [(w, [next(p for p in word_pos if labels[p] == w)]) for w in words]
    else:
        rows += [(labels[p], [p]) for p in word_pos if labels[p].lower() not in STOPWORDS][:max_words]
    return rows


def check_choices(groups: dict[str, list[int]], labels: Sequence[str], visual_tokens: Sequence[int] | None = None,
                  words: Sequence[str] | None = None) -> None:
    """The asked-for visual tokens and words exist in the condition's context: checked from its labels alone,
    so ``bench attention`` refuses before capturing any map."""
    vis = groups.get("visual") or []
    if visual_tokens:
        if not vis:
            raise_user("--visual-tokens given, but the condition has no visual-prompt tokens",
                       "drop --visual-tokens (it applies to ORCA's visual prompt)")
        bad = [k for k in visual_tokens if not 1 <= k <= len(vis)]
        if bad:
            raise_user(f"visual token(s) {bad} out of range", f"choose from 1..{len(vis)}")
    if words:
        present = [labels[p] for p in groups.get("words", [])]
        missing = [w for w in words if w not in present]
        if missing:
            raise_user(f"word(s) {', '.join(missing)} not in the prompt",
                       f"choose from: {' '.join(present)}" if present else "this condition's prompt has no words: drop --words")


def raise_user(problem: str, fix: str):
    from bench.errors import UserError

    raise UserError(problem, fix)


def choose_times(n_frames: int, columns: int) -> list[int]:
    if n_frames <= 0:
        raise ValueError("no frames")
    columns = max(1, min(columns, n_frames))
    return torch.linspace(0, n_frames - 1, columns).round().long().tolist()


def attention_figure(frames: torch.Tensor, result: AttentionResult, rows: list[tuple[str, list[int]]],
                     path: str | Path, times: Sequence[int] | None = None, title: str = "") -> Path:
    """PNG: columns = frames (uint8 (N, H, W, 3)), rows = token groups, maps overlaid on the frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.io import write_bytes

    n = len(frames)
    times = list(times) if times is not None else list(range(n))
    H, W = int(frames.shape[1]), int(frames.shape[2])
    fig, axes = plt.subplots(len(rows) + 1, len(times), figsize=(1.6 * len(times) + 0.6, 1.6 * (len(rows) + 1)),
                             squeeze=False)
    for c, t in enumerate(times):
        img = frames[c].cpu().numpy()
        axes[0, c].imshow(img)
        axes[0, c].set_title(f"frame {t + 1}", fontsize=8)
        for r, (label, pos) in enumerate(rows, start=1):
            m = result.maps[c, pos].mean(0)[None, None]
            m = F.interpolate(m, size=(H, W), mode="bilinear", align_corners=False)[0, 0]
            m = (m - m.min()) / (m.max() - m.min() + 1e-8)
            axes[r, c].imshow(img)
            axes[r, c].imshow(m.numpy(), cmap="jet", alpha=0.5, vmin=0, vmax=1)
    for r in range(len(rows) + 1):
        for c in range(len(times)):
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
        axes[r, 0].set_ylabel("frame" if r == 0 else rows[r - 1][0], fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97) if title else None)
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_bytes(path, buf.getvalue())
    return Path(path)


# -- softmax weights or the raw scores before it (the paper's Fig. A) ------------------------------------
#: "softmax": the attention weights (rows sum to 1 over the tokens); "pre-softmax": the raw scores
#: q.k / sqrt(d) of the same heads and modules, averaged the same way; "both": each row twice, weights then
#: scores (Fig. A shows <bos> and <eos> both ways).
SCORE_KINDS = ("softmax", "pre-softmax", "both")


def shown_maps(result: AttentionResult, rows: list[tuple[str, list[int]]], kind: str):
    """(result whose ``maps`` are what the figure shows, its rows) for a ``SCORE_KINDS`` entry."""
    import dataclasses

    if kind == "softmax":
        return result, rows
    if result.scores is None:
        raise RuntimeError("pre-softmax scores were not kept (cross_attention(keep_scores=True))")
    if kind == "pre-softmax":
        return dataclasses.replace(result, maps=result.scores), [(f"{label} (pre-softmax)", pos) for label, pos in rows]
    t = result.maps.shape[1]  # both: scores appended after the weights along the token axis
    both = dataclasses.replace(result, maps=torch.cat([result.maps, result.scores], dim=1))
    return both, [r for label, pos in rows
                  for r in ((f"{label} (softmax)", pos), (f"{label} (pre-softmax)", [p + t for p in pos]))]


# -- a figure for a run (what `bench attention` calls) ---------------------------------------------------
#: Where a figure goes without ``out``: relative to the current folder, as ``results/`` is for a run.
DEFAULT_FOLDER = Path("results") / "figures" / "attention"


def checkpoint_for(run: str | Path) -> Path:
    """A checkpoint path from ``--run``: the checkpoint itself, or the record JSON of the run."""
    from bench.runkey import checkpoint_for as key_checkpoint

    path = key_checkpoint(run)  # the run key's checkpoint of a record (bench.runkey), or the .pt given
    if not path.exists():
        raise_user(f"no checkpoint at {str(path)!r}",
                   "give a checkpoint written by `bench run` (results/checkpoints/...pt) or its record JSON")
    return path


def load_run(task: str | None, method: str | None, seed: int = 0, profile: str = "tiny",
             overrides: dict | None = None, run: str | None = None, notes: list[str] | None = None,
             episode: int | None = None):
    """(config, demos, encoder, condition) of a run: from its checkpoint (``bench.runner`` layout: task,
    method, seed, profile, overrides, and the trained state under ``agent`` with ``condition.`` keys), or
    freshly built from names (tiny models by default; a learnable condition is then untrained).
    ``episode``, when given, is checked against the demos before any model is built."""
    from bench.build import build_condition, build_encoder, resolve_run
    from bench.cache import cache_root
    from bench.frames import demo_frames
    from bench.demo_source import run_demos

    notes = notes if notes is not None else []
    state = None
    if run:
        from bench.checkpoint import load_final

        ck = load_final(checkpoint_for(run))
        for given, saved, what in ((task, ck["task"], "task"), (method, ck["method"], "method")):
            if given and given != saved:
                raise_user(f"--{what} {given!r} but the run is {what} {saved!r}", f"drop --{what} or pass {saved!r}")
        task, method, seed, profile = ck["task"], ck["method"], int(ck["seed"]), ck["profile"]
        overrides = {**ck.get("overrides", {}), **(overrides or {})}
        state = {k[len("condition."):]: v for k, v in ck["agent"].items() if k.startswith("condition.")}
    if not task or not method:
        raise_user("no task or method given", "pass --task and --method, or --run CHECKPOINT")
    cfg = resolve_run(task, method, seed, profile, overrides)
    if cfg.condition is None:
        raise_user(f"method {cfg.method.name!r} has no condition, so its encoder has no cross-attention to show",
                   "choose an SD-based method: scr, text-simple, coop, tadp, orca, ...")
    if not type(cfg.encoder).unet_cross_attention:  # known from the config: refused before any model is built
        raise_user(f"encoder {cfg.encoder.name!r} has no U-Net cross-attention to capture",
                   "choose a method on SD 1.5 (SD 3's joint attention is not captured by bench attention)")
    demos = run_demos(cfg)  # the run's own demonstrations (profile.demo_source)
    if episode is not None and not 0 <= episode < len(demos.episodes):
        raise_user(f"episode {episode} of {len(demos.episodes)} demos", f"use --episode 0..{len(demos.episodes) - 1}")
    encoder = build_encoder(cfg)

    def all_frames() -> torch.Tensor:  # what the runner gives conditions (TADP inverts on these)
        return torch.from_numpy(demo_frames(cfg.task, demos, cfg.profile.image_size))

    condition = build_condition(cfg, encoder, all_frames, cache_dir=str(cache_root() / "conditions"),
                                extra={"demos": demos.checksum(), "image_size": cfg.profile.image_size})
    if state is not None:
        condition.load_state_dict(state, strict=True)
    elif not condition.static:
        notes.append(f"no --run: condition {cfg.condition.name!r} is untrained (random init), so its maps show no learning")
    condition.eval()
    return cfg, demos, encoder, condition, state is not None


def run_figure(task: str | None, method: str | None, seed: int = 0, profile: str = "tiny",
               overrides: dict | None = None, run: str | None = None, columns: int = 6, episode: int = 0,
               visual_tokens: Sequence[int] | None = None, words: Sequence[str] | None = None,
               out: str | Path | None = None, resolution: int | None = None,
               scores: str = "softmax") -> tuple[Path, list[str]]:
    """Capture the run's attention on one demo episode and write the PNG; returns its path and notes.
    ``scores``: what the maps show (``SCORE_KINDS``; the paper's Fig. A puts both side by side)."""
    from bench.frames import demo_frames
    from suites.demos import DemoSet

    if scores not in SCORE_KINDS:
        raise_user(f"unknown --scores {scores!r}", f"choose from {', '.join(SCORE_KINDS)}")
    notes: list[str] = []
    cfg, demos, encoder, condition, trained = load_run(task, method, seed, profile, overrides, run, notes,
                                                       episode=episode)
    check_choices(condition_groups(condition), condition.token_labels(), visual_tokens, words)
    if resolution is not None and resolution > cfg.profile.image_size:  # (B, 77, R, R) maps: 1000 is ~2 GB
        raise_user(f"--resolution {resolution} is over the frames' side ({cfg.profile.image_size} px in profile "
                   f"{cfg.profile.name!r})", f"give at most {cfg.profile.image_size}, e.g. "
                   f"{cfg.profile.image_size // 8} (the latent grid), or leave --resolution out")
    ep = demos.episodes[episode]
    ep_frames = torch.from_numpy(demo_frames(cfg.task, DemoSet(demos.task, [ep], demos.meta), cfg.profile.image_size))
    times = choose_times(len(ep_frames), columns)
    frames = ep_frames[times]
    result = cross_attention(encoder, condition, frames, resolution=resolution, keep_scores=scores != "softmax")
    result, rows = shown_maps(result, default_rows(result, visual_tokens=visual_tokens, words=words), scores)
    if out is None:
        suffix = "" if scores == "softmax" else f"-{scores}"
        out = DEFAULT_FOLDER / \
            f"{cfg.profile.name}-{cfg.task.name}-{cfg.method.name}-seed{cfg.seed}{suffix}.png"
    untrained = not trained and not condition.static
    title = f"{cfg.task.name} / {cfg.method.label or cfg.method.name} ({cfg.profile.name}, seed {cfg.seed}" + \
            (", untrained" if untrained else "") + f", episode {episode})" + \
            {"softmax": "", "pre-softmax": ": pre-softmax scores q.k/sqrt(d)",
             "both": ": softmax weights and pre-softmax scores"}[scores]
    return attention_figure(frames, result, rows, out, times=times, title=title), notes
