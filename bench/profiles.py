"""Profiles decide sizes and budgets; code never branches on a profile's name.

``paper`` follows ../shared/reference/protocol.md (ORCA + CortexBench).  ``tiny`` keeps the same pipeline
with small models (seeded random weights) and small budgets, so it runs on a 2-core CPU; its numbers are
never paper numbers and every record names its profile.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from bench.errors import unknown_name


@dataclass(frozen=True)
class Profile:
    name: str
    #: "tiny": encoders build small configs of their real classes with seeded random weights;
    #: "full": the published architectures with real weights loaded from disk.
    model_size: Literal["tiny", "full"]
    #: Side of the square frames rendered for the encoder (CortexBench: 256).
    image_size: int
    #: Expert demonstrations used for training, per suite (paper: DMC 5, MetaWorld 5, Adroit 2).
    demos: dict[str, int] = field(default_factory=dict)
    #: Behaviour-cloning epochs (paper: 100).
    epochs: int = 100
    #: Online evaluation every this many epochs (paper: 10); the last epoch is always evaluated.
    eval_every: int = 10
    #: Evaluation episodes per evaluation, per suite (CortexBench: DMC 10, MetaWorld 25, Adroit 25).
    eval_episodes: dict[str, int] = field(default_factory=dict)
    #: Steps per evaluation episode, per suite; a suite not named runs the task's own horizon (the
    #: protocol).  A budget for small profiles: evaluation dominates a tiny run (render + encoder per step).
    eval_horizon: dict[str, int] = field(default_factory=dict)
    #: Evaluation episode i starts from seed eval_seed + i, so every evaluation sees the same starts.
    eval_seed: int = 100_000
    #: Frames of history fed to the policy (CortexBench: 3).
    history: int = 3
    #: How history embeddings are fused: "concat" (SCR) or "diff" ([e_t-e_t-1, e_t-1-e_t-2, e_t], CortexBench).
    history_fusion: Literal["concat", "diff"] = "concat"
    batch_size: int = 256
    #: Gradient steps per epoch; 0 = one full pass over the demonstrations (the protocol).  A budget for
    #: small profiles: learnable conditions run the U-Net forward and backward on every step.
    steps_per_epoch: int = 0
    #: Cap on steps per epoch when features cannot be cached (learnable condition or trained encoder: every
    #: step runs the U-Net or ViT forward and backward on ~3 x batch frames); 0 = ``steps_per_epoch``.
    upstream_steps_per_epoch: int = 0
    #: Batch size of those upstream steps; 0 = ``batch_size``.
    upstream_batch_size: int = 0
    lr: float = 1e-3
    #: Output channels of the compression layer applied to every method's feature map (paper: 48).
    compression_channels: int = 48
    #: Hidden width and depth of the BatchNorm MLP policy (CortexBench: 256 x 3).
    policy_hidden: int = 256
    policy_layers: int = 3
    #: Seeds a table is run with (paper: 3 seeds).
    seeds: tuple[int, ...] = (0, 1, 2)
    #: Textual-inversion steps that learn TADP's [S*] token before behaviour cloning.
    textual_inversion_steps: int = 500
    #: CPU threads for torch in a run; 0 = torch's default (all cores, or cores // jobs in a sweep).  Small
    #: models run fastest on one thread (the tiny SD U-Net: 4.5 vs 14 ms a frame on 1 vs 2 threads, the
    #: kernels are too small to split), and a fixed count makes records the same on any machine.
    torch_threads: int = 0
    #: Worker processes for online evaluation (each with its own simulator and renderer).
    eval_workers: int = 1
    #: Episodes stepped in lockstep (one encoder batch).  Results depend on this grouping (batched float
    #: math), never on ``eval_workers``: groups are fixed, workers only share them out.
    eval_batch: int = 5
    #: Numeric precision of the frozen encoders' features and of the learnable-condition step (and TADP's
    #: textual inversion): "fp32", or "bf16" autocast (bench/precision.py; measured in
    #: benchmarks/precision.py).  The policy always trains in float32.  Part of every feature-cache key.
    precision: Literal["fp32", "bf16"] = "fp32"
    #: Encoder settings this profile gives every method whose encoder has them, before the method's own
    #: options and ``--set encoder.*``.  The paper profile draws SCR's noise per image
    #: (``{"noise": "per-frame"}``, encoders/sd15.py); tiny keeps SD's shared draw.
    encoder_defaults: dict = field(default_factory=dict)
    #: Where the training demonstrations come from: "generated" (this bench's experts, data/demos/) or
    #: "imported" (CortexBench episodes from `bench demos import`, frames kept; bench/demo_source.py).
    demo_source: Literal["generated", "imported"] = "generated"

    def demos_for(self, suite: str) -> int:
        return int(self.demos[suite])

    def eval_episodes_for(self, suite: str) -> int:
        return int(self.eval_episodes[suite])

    def eval_horizon_for(self, task) -> int:
        """Steps of an evaluation episode of ``task``: the profile's cap for its suite, else its horizon."""
        cap = int(self.eval_horizon.get(task.suite, 0))
        return min(cap, task.horizon) if cap > 0 else task.horizon

    def eval_epochs(self) -> list[int]:
        epochs = [e for e in range(self.eval_every, self.epochs + 1, self.eval_every)]
        if not epochs or epochs[-1] != self.epochs:
            epochs.append(self.epochs)
        return epochs

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PROFILES: dict[str, Profile] = {
    "paper": Profile(
        name="paper",
        model_size="full",
        image_size=256,
        demos={"dmc": 5, "metaworld": 5, "adroit": 2},
        epochs=100,
        eval_every=10,
        eval_episodes={"dmc": 10, "metaworld": 25, "adroit": 25},
        history=3,
        batch_size=256,
        lr=1e-3,
        compression_channels=48,
        seeds=(0, 1, 2),
        textual_inversion_steps=500,
        # SCR samples fresh noise for every image (sqrt(1 - abar_0) = 0.029 at t = 0).
        encoder_defaults={"noise": "per-frame"},
    ),
    "tiny": Profile(
        name="tiny",
        model_size="tiny",
        image_size=64,
        demos={"dmc": 5, "metaworld": 5, "adroit": 2},
        # Budgets sized so `make table1` (8 methods x 10 tasks x 3 seeds = 240 runs) fits in 15 minutes on
        # a 2-core CPU (README, "Speed").  Evaluation is the hot path: a lockstep step costs a render plus an
        # encoder call at batch 1 (~6 ms for the traced tiny SD U-Net + VAE), so tiny evaluates once, at
        # the end, one episode with a capped horizon; the demos, the models' classes and the pipeline are
        # the paper's.  `--set profile.eval_horizon={}` (etc.) restores any part of the protocol.
        epochs=10,
        eval_every=10,
        eval_episodes={"dmc": 1, "metaworld": 1, "adroit": 3},
        # The experts solve the MetaWorld tasks in 60-110 steps (one bin-picking demo: 208).
        eval_horizon={"dmc": 200, "metaworld": 150},
        history=3,
        # The compression conv's forward and backward dominate a step (~5 ms at batch 64 on one core).
        batch_size=32,
        steps_per_epoch=40,
        lr=1e-3,
        compression_channels=16,
        policy_hidden=256,
        # Learnable conditions run the U-Net (and ORCA the text encoder per frame) forward and backward on
        # ~3 x batch frames a step: ~0.3 s (CoOp) to ~0.65 s (ORCA) at batch 64 on one core, so tiny runs
        # take few, small upstream steps.
        upstream_steps_per_epoch=2,
        upstream_batch_size=16,
        torch_threads=1,
        seeds=(0, 1, 2),
        textual_inversion_steps=20,
    ),
}


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise unknown_name("profile", name, PROFILES)
    return PROFILES[name]
