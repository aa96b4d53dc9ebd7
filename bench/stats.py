"""Statistics of a table cell: mean and spread over seeds, and a bootstrap confidence interval.

A cell is one (method, task) with one record per seed.  Its reported value per seed is the record's
``best``: the best evaluation's mean over episodes (the paper's "best success rate among the online
evaluation trials"; for DMC the same rule on the normalized score).

* mean: the mean over seeds of ``best``.
* std: the sample standard deviation over seeds (ddof = 1; NaN with one seed).  The paper does not say
  which it prints; ddof = 1 reproduces its numbers (e.g. 96, 100, 100 -> 98.7 +- 2.3).
* 95% CI, a two-level (seeds, then episodes) percentile bootstrap:
    for each seed s, take the per-episode metrics x_s1..x_sn of its best evaluation (the evaluation with
    the highest mean; the earliest on ties);  one replicate draws S seeds with replacement from the S
    seeds, then for each drawn seed draws n_s of its episodes with replacement; the replicate's value is
    the mean over the drawn seeds of the means of their drawn episodes.  B = 2000 replicates from
    ``numpy.random.default_rng(0)``; the interval is the 2.5th and 97.5th percentiles.
  The best evaluation is chosen once, on all episodes, and not re-chosen inside replicates: the interval
  describes seed and episode noise of the reported evaluation, not the optimism of picking the best of
  several evaluations.  A seed whose record carries no episodes contributes its ``best`` as one value.
* Paired difference against a reference method (SCR in the main tables), per task: the difference of the
  two cells' means over the seeds both have, with the same two-level bootstrap on the per-seed
  differences.  Seeds pair by seed number (the same demonstrations and training seed); episodes pair by
  their start seed (episode i of every method starts from ``eval_seed + i``), so inside a seed the same
  episode indices are drawn for both methods; where the two evaluations' start seeds differ, each side's
  episodes are drawn on their own.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

N_BOOT = 2000
LEVEL = 0.95


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample std (ddof = 1) over seeds; (nan, nan) for no values, std nan for one."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return math.nan, math.nan
    return float(x.mean()), (float(x.std(ddof=1)) if x.size > 1 else math.nan)


def best_evaluation(record: dict[str, Any]) -> dict[str, Any] | None:
    """The evaluation a record reports: the highest mean, the earliest epoch on ties."""
    evals = record.get("evaluations") or []
    if not evals:
        return None
    return max(evals, key=lambda e: (e["mean"], -e["epoch"]))


def best_episodes(record: dict[str, Any]) -> np.ndarray:
    """Per-episode metrics of the reported evaluation; ``[best]`` if the record holds no episodes."""
    ev = best_evaluation(record)
    eps = [e["metric"] for e in (ev or {}).get("episodes", []) if "metric" in e]
    if not eps:
        return np.asarray([record["best"]], dtype=float)
    return np.asarray(eps, dtype=float)


def bootstrap_ci(episodes_per_seed: Sequence[Sequence[float]], n_boot: int = N_BOOT, level: float = LEVEL,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile CI of the mean over seeds of per-seed episode means, resampling seeds then episodes."""
    groups = [np.asarray(g, dtype=float) for g in episodes_per_seed if len(g)]
    if not groups:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    n_seeds = len(groups)
    # means[s, b, j]: seed s's episodes resampled for slot j of replicate b (drawn for every seed, then
    # picked by the seed drawn into that slot, which keeps the two levels independent).
    means = np.stack([g[rng.integers(0, len(g), size=(n_boot, n_seeds, len(g)))].mean(axis=2) for g in groups])
    return _percentiles(_pick_seeds(rng, means), level)


def _pick_seeds(rng: np.random.Generator, means: np.ndarray) -> np.ndarray:
    """Replicates from ``means[s, b, j]`` (seed s resampled for slot j of replicate b): draw the seed of
    every slot with replacement, average the slots."""
    n_seeds, n_boot = means.shape[0], means.shape[1]
    picked = rng.integers(0, n_seeds, size=(n_boot, n_seeds))
    b_idx, j_idx = np.meshgrid(np.arange(n_boot), np.arange(n_seeds), indexing="ij")
    return means[picked, b_idx, j_idx].mean(axis=1)


def _percentiles(replicates: np.ndarray, level: float) -> tuple[float, float]:
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(replicates, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def episode_seeds(record: dict[str, Any]) -> list | None:
    """Start seeds of the reported evaluation's episodes (None when the record holds no episodes)."""
    ev = best_evaluation(record)
    seeds = [e.get("seed") for e in (ev or {}).get("episodes", []) if "metric" in e]
    return seeds if seeds and None not in seeds else None


def paired_difference(records: Sequence[dict[str, Any]], reference: Sequence[dict[str, Any]],
                      n_boot: int = N_BOOT, level: float = LEVEL, seed: int = 0) -> dict[str, Any]:
    """Mean over shared seeds of (method - reference) best-evaluation means, with a two-level paired
    bootstrap CI (module docstring).  Keys: diff, ci_low, ci_high, pairs (shared seeds), paired_episodes
    (whether every pair could also be paired episode by episode), episodes (the fewest episodes of one side
    of a pair)."""
    ref = {int(r["seed"]): r for r in reference}
    pairs = [(r, ref[int(r["seed"])]) for r in sorted(records, key=lambda r: int(r["seed"])) if int(r["seed"]) in ref]
    if not pairs:
        return {"diff": math.nan, "ci_low": math.nan, "ci_high": math.nan, "pairs": 0, "paired_episodes": False,
                "episodes": 0}
    diff = float(np.mean([float(a["best"]) - float(b["best"]) for a, b in pairs]))
    rng = np.random.default_rng(seed)
    n = len(pairs)
    means, all_paired, fewest = [], True, None
    for a, b in pairs:
        xa, xb = best_episodes(a), best_episodes(b)
        fewest = min(len(xa), len(xb), fewest or len(xa))
        sa, sb = episode_seeds(a), episode_seeds(b)
        if sa is not None and sa == sb:  # same start states: draw the same episodes for both
            d = xa - xb
            means.append(d[rng.integers(0, len(d), size=(n_boot, n, len(d)))].mean(axis=2))
        else:
            all_paired = False
            means.append(xa[rng.integers(0, len(xa), size=(n_boot, n, len(xa)))].mean(axis=2)
                         - xb[rng.integers(0, len(xb), size=(n_boot, n, len(xb)))].mean(axis=2))
    lo, hi = _percentiles(_pick_seeds(rng, np.stack(means)), level)
    return {"diff": diff, "ci_low": lo, "ci_high": hi, "pairs": n, "paired_episodes": all_paired, "episodes": fewest}


def seed_means(records: Sequence[dict[str, Any]]) -> list[float]:
    return [float(r["best"]) for r in records]


def cell_stats(records: Sequence[dict[str, Any]], n_boot: int = N_BOOT) -> dict[str, float]:
    """mean, std, n, ci_low, ci_high of the ok records of one cell."""
    mean, std = mean_std(seed_means(records))
    lo, hi = bootstrap_ci([best_episodes(r) for r in records], n_boot=n_boot) if records else (math.nan, math.nan)
    return {"mean": mean, "std": std, "n": len(records), "ci_low": lo, "ci_high": hi}
