"""What frozen features know: linear (ridge) probes from an encoder's features to the simulator state.

Targets: what one frame can show of the state (``target_columns``: DMC's observation without velocities,
else the joint positions), each dimension standardised on the probe's training frames (dimensions constant
there are dropped); velocities are left out (one frame cannot show them).
Features: the encoder's dense map, average-pooled to at most ``POOL`` x ``POOL`` cells, flattened, standardised.
Ridge strength: chosen on the validation rollouts from ``ALPHAS``; score: mean R^2 over dimensions on the test
rollouts, each dimension's R^2 floored at 0 (``r2``) (pretraining/corpus.py's split: recipes never train on
those rollouts).

Every pretrained encoder is compared with its random twin: the same architecture and loader, every layer
re-initialised by its own default init under a fixed seed.  SD gets two twins (random U-Net on the trained
VAE, and all random), per-layer and per-timestep rows, and raw pixels are the floor every row should beat.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

ALPHAS = tuple(10.0 ** k for k in range(-2, 6))
POOL = 4
#: The floor row every table has (``raw_pixel_features``).
PIXELS_ROW = "raw pixels 16x16"
#: Frames per task and split, evenly spaced over the split (the cost of a probe row is its frames' features).
SPLIT_FRAMES = {"train": 300, "val": 100, "test": 150}


def _spaced(idx: np.ndarray, n: int | None) -> np.ndarray:
    """``n`` indices evenly spaced over ``idx`` (all of them when ``n`` is None or not fewer)."""
    return idx if n is None or len(idx) <= n else idx[np.linspace(0, len(idx) - 1, n).round().astype(int)]


def ridge_fit_predict(xtr: np.ndarray, ytr: np.ndarray, xs: list[np.ndarray], alpha: float) -> list[np.ndarray]:
    """Closed-form ridge (dual form when features outnumber frames); inputs already standardised."""
    xtr, ytr = torch.from_numpy(xtr).double(), torch.from_numpy(ytr).double()
    n, d = xtr.shape
    if d > n:
        k = xtr @ xtr.T + alpha * torch.eye(n, dtype=torch.float64)
        w = xtr.T @ torch.linalg.solve(k, ytr)
    else:
        w = torch.linalg.solve(xtr.T @ xtr + alpha * torch.eye(d, dtype=torch.float64), xtr.T @ ytr)
    return [(torch.from_numpy(x).double() @ w).numpy() for x in xs]


def r2(pred: np.ndarray, y: np.ndarray) -> float:
    """Mean over dimensions of max(0, 1 - SSE / SST).  Floored at 0 per dimension: a dimension no frame can
    show (a hinge angle that has wound past 2 pi, a ball position the training rollouts never varied) gives
    a large negative R^2 for every representation alike, which would drown the differences that matter."""
    sse = ((pred - y) ** 2).sum(0)
    sst = ((y - y.mean(0)) ** 2).sum(0)
    ok = sst > 1e-12
    return float(np.mean(np.clip(1.0 - sse[ok] / sst[ok], 0.0, None))) if ok.any() else float("nan")


def probe_scores(feats: dict[str, np.ndarray], targets: dict[str, np.ndarray]) -> dict:
    """``feats``/``targets`` for "train", "val", "test" -> {"r2": test R^2, "alpha": chosen}."""
    mu, sd = feats["train"].mean(0), feats["train"].std(0) + 1e-6
    x = {k: (v - mu) / sd for k, v in feats.items()}
    tmu, tsd = targets["train"].mean(0), targets["train"].std(0)
    keep = tsd > 1e-6
    y = {k: (v[:, keep] - tmu[keep]) / tsd[keep] for k, v in targets.items()}
    best = None
    for a in ALPHAS:
        pv, = ridge_fit_predict(x["train"], y["train"], [x["val"]], a)
        score = r2(pv, y["val"])
        if best is None or score > best[0]:
            best = (score, a)
    pt, = ridge_fit_predict(x["train"], y["train"], [x["test"]], best[1])
    return {"r2": r2(pt, y["test"]), "alpha": best[1], "val_r2": best[0]}


def pooled(maps: torch.Tensor) -> np.ndarray:
    if maps.dim() == 4:
        h, w = maps.shape[-2:]
        if h > POOL or w > POOL:
            maps = F.adaptive_avg_pool2d(maps, (min(h, POOL), min(w, POOL)))
    return maps.flatten(1).float().numpy()


def randomize(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Re-initialise every layer by its own default init (``reset_parameters``), and free parameters
    (position embeddings, class tokens) as N(0, 0.02), under ``seed``: the random twin of a trained model."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for m in module.modules():
            if hasattr(m, "reset_parameters") and callable(m.reset_parameters):
                m.reset_parameters()
            for name, p in m.named_parameters(recurse=False):
                if not hasattr(m, "reset_parameters") and p.dim() >= 1:
                    with torch.no_grad():
                        p.normal_(0.0, 0.02)
    return module


@dataclass(frozen=True)
class ProbeRow:
    """One probed representation: a registered encoder (with settings) and whether parts are randomised."""

    label: str
    encoder: str
    settings: dict = dataclasses.field(default_factory=dict)
    #: Sub-modules re-initialised for the random twin ("*" = the whole encoder), e.g. ("unet",).
    randomize: tuple[str, ...] = ()
    family: str = ""


def sd_rows(layers=("down_1", "down_2", "down_3", "mid"), timesteps=(0, 100, 200)) -> list[ProbeRow]:
    rows = [ProbeRow("SD 1.5 small (d+m, t=0)", "sd15", family="sd15"),
            ProbeRow("SD 1.5 small, random U-Net (trained VAE)", "sd15", randomize=("unet",), family="sd15"),
            ProbeRow("SD 1.5 small, all random", "sd15", randomize=("*",), family="sd15")]
    rows += [ProbeRow(f"SD 1.5 small {l} (t=0)", "sd15", {"layers": (l,)}, family="sd15-layer") for l in layers]
    rows += [ProbeRow(f"SD 1.5 small {l}, random U-Net", "sd15", {"layers": (l,)}, ("unet",), family="sd15-layer")
             for l in layers]
    rows += [ProbeRow(f"SD 1.5 small d+m, t={t}", "sd15", {"timestep": t}, family="sd15-timestep")
             for t in timesteps if t]
    return rows


def backbone_rows() -> list[ProbeRow]:
    rows = []
    for enc, label in (("clip", "CLIP small"), ("vc1", "VC-1 small"), ("dinov2-base", "DINOv2 small"),
                       ("siglip", "SigLIP small"), ("sd-vae", "SD-VAE small"), ("theia", "Theia small")):
        rows.append(ProbeRow(label, enc, family=enc))
        rows.append(ProbeRow(f"{label}, random twin", enc, randomize=("*",), family=enc))
    return rows


# -- running the probes ------------------------------------------------------------------------------------
def target_columns(task: str):
    """Which state numbers a single frame should show: DMC's own observation without its velocity entries
    (DMC writes body angles as orientation cosines and drops the untracked root x, both of which raw qpos
    has: an accumulated torso angle or a camera-tracked x position is not readable from a frame); elsewhere
    the joint positions (qpos) -> ("obs", column indices) or ("qpos", nq)."""
    from bench.registry import TASKS

    spec = TASKS.get(task)
    env = spec.make_env()
    try:
        if spec.suite == "dmc":
            cols, i = [], 0
            for key, arr in env._env.observation_spec().items():
                n = int(np.prod(arr.shape)) if arr.shape else 1
                if "velocity" not in key:
                    cols += list(range(i, i + n))
                i += n
            return "obs", np.asarray(cols)
        model = getattr(env, "model", None) or env.raw.model
        return "qpos", int(model.nq)
    finally:
        env.close()


def probe_frames(task: str, size: int = 64, train_frames: int | None = SPLIT_FRAMES["train"]
                 ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Frames and state targets (``target_columns``) of the probe's train (``train_frames`` evenly spaced over
    the recipes' split, None: all of it, about 1,100-1,250 a task), val and test splits."""
    from pretraining.corpus import load_task_corpus

    c = load_task_corpus(task, size)
    kind, cols = target_columns(task)
    target = c.obs[:, cols] if kind == "obs" else c.states[:, 1:1 + cols]
    idx = {k: _spaced(c.split(k), n) for k, n in {**SPLIT_FRAMES, "train": train_frames}.items()}
    return {k: c.frames[v] for k, v in idx.items()}, {k: target[v].astype(np.float64) for k, v in idx.items()}


def build_row_encoder(row: ProbeRow, profile, seed: int = 0):
    from bench.build import FROZEN_ENCODER_SEED, profile_encoder
    from bench.config import override

    cfg = override(profile_encoder(row.encoder, profile), row.settings, "probe.")
    enc = cfg.build(profile.model_size, FROZEN_ENCODER_SEED)
    for part in row.randomize:
        randomize(enc if part == "*" else getattr(enc, part), 1000 + seed)
    return enc.eval()


@torch.no_grad()
def row_features(enc, frames: np.ndarray, chunk: int = 64) -> np.ndarray:
    x = torch.from_numpy(frames)
    ctx = enc.text.encode_text("") if enc.takes_context else None  # SD: the null condition (SCR)
    out = []
    for i in range(0, len(x), chunk):
        prepared = enc.prepare(x[i:i + chunk])
        out.append(pooled(enc.features(prepared, ctx.expand(len(prepared), -1, -1) if ctx is not None else None)))
    return np.concatenate(out)


def raw_pixel_features(frames: np.ndarray, side: int = 16) -> np.ndarray:
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
    return F.interpolate(x, size=(side, side), mode="area").flatten(1).numpy()


def run_probes(rows: list[ProbeRow], tasks: list[str], profile, seeds=(0, 1), progress=print,
               train_frames: int | None = SPLIT_FRAMES["train"]) -> list[dict]:
    """One dict per (row, task, seed of the random twin): R^2 and the chosen alpha."""
    data = {t: probe_frames(t, profile.image_size, train_frames) for t in tasks}
    results = []
    for t in tasks:
        frames, targets = data[t]
        feats = {k: raw_pixel_features(v) for k, v in frames.items()}
        results.append({"row": PIXELS_ROW, "family": "pixels", "task": t, "seed": 0,
                        "train_frames": len(frames["train"]), **probe_scores(feats, targets)})
    for row in rows:
        for seed in (seeds if row.randomize else seeds[:1]):
            enc = build_row_encoder(row, profile, seed)
            for t in tasks:
                frames, targets = data[t]
                feats = {k: row_features(enc, v) for k, v in frames.items()}
                results.append({"row": row.label, "family": row.family, "task": t, "seed": seed,
                                "dims": int(feats["train"].shape[1]), "train_frames": len(frames["train"]),
                                **probe_scores(feats, targets)})
            progress(f"probe {row.label} (seed {seed}): mean R^2 "
                     f"{np.mean([r['r2'] for r in results if r['row'] == row.label and r['seed'] == seed]):.3f}")
            del enc
    return results


def summarise(results: list[dict], tasks: list[str]):
    """(row -> {task: mean R^2 over twin seeds}, ordered rows)."""
    table: dict[str, dict[str, list[float]]] = {}
    for r in results:
        table.setdefault(r["row"], {}).setdefault(r["task"], []).append(r["r2"])
    return {row: {t: float(np.mean(v[t])) for t in tasks if t in v} for row, v in table.items()}


def wins(summary: dict, trained: str, twin: str) -> tuple[int, int]:
    """Tasks on which ``trained`` beats ``twin``, out of the tasks both have."""
    a, b = summary.get(trained, {}), summary.get(twin, {})
    common = [t for t in a if t in b]
    return sum(a[t] > b[t] for t in common), len(common)


def wins_over_every_seed(results: list[dict], trained: str, twin: str) -> tuple[int, int]:
    """Tasks on which ``trained`` beats every seed of ``twin`` (not only their mean), out of the tasks both have:
    a win that no random initialisation reaches."""
    mine = {r["task"]: r["r2"] for r in results if r["row"] == trained}
    best: dict[str, float] = {}
    for r in results:
        if r["row"] == twin:
            best[r["task"]] = max(best.get(r["task"], -np.inf), r["r2"])
    common = [t for t in mine if t in best]
    return sum(mine[t] > best[t] for t in common), len(common)


def seed_spread(results: list[dict], row: str) -> str:
    """" (its seeds' mean R^2: a to b)" for a row probed under several twin seeds, else "": how far apart two
    random initialisations of one architecture land, the noise floor of a pretrained-vs-twin difference."""
    per_seed: dict[int, list[float]] = {}
    for r in results:
        if r["row"] == row:
            per_seed.setdefault(r["seed"], []).append(r["r2"])
    if len(per_seed) < 2:
        return ""
    means = sorted(float(np.mean(v)) for v in per_seed.values())
    return f" (its {len(means)} seeds' mean R^2: {means[0]:.3f} to {means[-1]:.3f})"


def markdown(summary: dict, tasks: list[str], caption: str) -> str:
    short = {t: t.replace("button-press-topdown", "button").replace("-easy", "").replace("walker-", "w-") for t in tasks}
    head = "| representation | " + " | ".join(short[t] for t in tasks) + " | mean |"
    lines = [caption, "", head, "|:--|" + "--:|" * (len(tasks) + 1)]
    for row, per in summary.items():
        vals = [per.get(t, float("nan")) for t in tasks]
        lines.append(f"| {row} | " + " | ".join(f"{v:.3f}" for v in vals) + f" | {np.nanmean(vals):.3f} |")
    return "\n".join(lines) + "\n"


def figure(summary: dict, pairs: list[tuple[str, str]], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.io import atomic_path

    fig, ax = plt.subplots(figsize=(7, 3.4), dpi=110)
    xs = np.arange(len(pairs))
    tr = [np.nanmean(list(summary[a].values())) for a, _ in pairs]
    rd = [np.nanmean(list(summary[b].values())) for _, b in pairs]
    ax.bar(xs - 0.2, tr, 0.4, label="pretrained here")
    ax.bar(xs + 0.2, rd, 0.4, label="random twin")
    if PIXELS_ROW in summary:
        ax.axhline(np.nanmean(list(summary[PIXELS_ROW].values())), color="k", ls="--", lw=1, label="raw pixels")
    ax.set_xticks(xs, [a.replace(" small", "").split(" (")[0] for a, _ in pairs], fontsize=8)
    ax.set_ylabel("held-out R$^2$ (qpos), mean over tasks")
    ax.set_title("Linear probes: small backbones vs their random twins (not paper models)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


PAIRS = [("SD 1.5 small (d+m, t=0)", "SD 1.5 small, all random"),
         ("CLIP small", "CLIP small, random twin"), ("VC-1 small", "VC-1 small, random twin"),
         ("DINOv2 small", "DINOv2 small, random twin"), ("SigLIP small", "SigLIP small, random twin"),
         ("SD-VAE small", "SD-VAE small, random twin"), ("Theia small", "Theia small, random twin")]
