"""Profiles decide sizes and budgets; code never branches on a profile's name.

``paper`` follows ../shared/reference/protocol.md (ORCA + CortexBench).  ``tiny`` keeps the same pipeline
with small models (seeded random weights) and small budgets, so it runs on a 2-core CPU; its numbers are
never paper numbers and every record names its profile.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from bench.errors import UserError, unknown_name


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
    #: Where models and training run: "cpu", "cuda", or "auto" (cuda when available, resolved when the run's
    #: config is, so a record names the device that ran it; bench/device.py).  Rendering, the simulator and
    #: every cache stay on the CPU.  CUDA floats differ from the CPU's, so a cuda run has its own label and
    #: its feature-cache keys name the device.
    device: Literal["cpu", "auto", "cuda"] = "cpu"
    #: ``torch.compile`` the policy (and, for learnable conditions, the condition + encoder forward of a
    #: training step); measured in benchmarks/compile.py (results/perf/compile.json).
    compile: bool = False
    #: Encoder settings this profile gives every method whose encoder has them, before the method's own
    #: options and ``--set encoder.*``.  The paper profile draws SCR's noise per image
    #: (``{"noise": "per-frame"}``, encoders/sd15.py); tiny keeps SD's shared draw.
    encoder_defaults: dict = field(default_factory=dict)
    #: Where the training demonstrations come from: "generated" (this bench's experts, data/demos/) or
    #: "imported" (CortexBench episodes from `bench demos import`, frames kept; bench/demo_source.py).
    demo_source: Literal["generated", "imported"] = "generated"
    #: Settings per registered encoder name, applied before the method's options and ``--set encoder.*`` (and to
    #: the visual encoders conditions build, e.g. ORCA's DINOv2): the ``small`` profile points every backbone
    #: at its pretrained small weights (weights/, `bench pretrain`) and their input size.  Paths relative to
    #: the repository stay relative in records.
    encoder_settings: dict = field(default_factory=dict)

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

    def validate(self, suites=None) -> "Profile":
        """Every checked field in range (``FIELD_MINIMUMS``, ``SUITE_FIELDS``), per-suite keys among
        ``suites`` when given; UserError naming the first bad setting and its fix.  Called when a run's
        config is resolved (bench.build.resolve_run), before any work."""
        return check_profile(self, suites)


PROFILES: dict[str, Profile] = {
    "paper": Profile(
        name="paper",
        model_size="full",
        image_size=256,
        # LIBERO-Long (Table B): LIBERO's 50 human demonstrations per task (`bench demos import FILE.hdf5`;
        # the scripted experts here store 10) and its 20 evaluation episodes.
        demos={"dmc": 5, "metaworld": 5, "adroit": 2, "libero": 50},
        epochs=100,
        eval_every=10,
        eval_episodes={"dmc": 10, "metaworld": 25, "adroit": 25, "libero": 20},
        history=3,
        batch_size=256,
        lr=1e-3,
        compression_channels=48,
        seeds=(0, 1, 2),
        textual_inversion_steps=500,
        # SCR samples fresh noise for every image (sqrt(1 - abar_0) = 0.029 at t = 0).
        encoder_defaults={"noise": "per-frame"},
        # Measured at full size on this AMX CPU (benchmarks/precision.py, results/perf/precision.json):
        # VAE 4.4x, U-Net 2.6x, DINOv2 3.5-6x, ORCA's training step 2.2x faster than fp32, features at
        # cosine >= 0.9998 to fp32 per layer (random weights).  Tiny stays fp32: its kernels are too small
        # to gain and autocast's casts cost more than they save (tiny ORCA eval 13 -> 72 ms a frame).
        precision="bf16",
    ),
    "tiny": Profile(
        name="tiny",
        model_size="tiny",
        image_size=64,
        # LIBERO: one scripted 600-step demonstration per task (600 frames to render, ~70 s a task on this
        # 2-core machine under load, cached after the first run).
        demos={"dmc": 5, "metaworld": 5, "adroit": 2, "libero": 1},
        # Budgets sized so `make table1` (8 methods x 10 tasks x 3 seeds = 240 runs) fits in 15 minutes on
        # a 2-core CPU (README, "Speed").  Evaluation is the hot path: a lockstep step costs a render plus an
        # encoder call at batch 1 (~6 ms for the traced tiny SD U-Net + VAE), so tiny evaluates once, at
        # the end, one episode with a capped horizon; the demos, the models' classes and the pipeline are
        # the paper's.  `--set profile.eval_horizon={}` (etc.) restores any part of the protocol.
        epochs=10,
        eval_every=10,
        eval_episodes={"dmc": 1, "metaworld": 1, "adroit": 3, "libero": 1},
        # The experts solve the MetaWorld tasks in 60-110 steps (one bin-picking demo: 208).  A LIBERO step
        # with its 64 px frame costs ~160 ms here (physics at 500 Hz + the scene's render; measured under
        # load), so 150 steps are ~25 s an episode; LIBERO's experts succeed at steps 118-161 (STUDY-1),
        # 244-327 (LIVING-1) and 269-275 (KITCHEN-3), so a tiny LIBERO cell checks the pipeline only.
        eval_horizon={"dmc": 200, "metaworld": 150, "libero": 150},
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


#: Smallest allowed value of each numeric field (a field not named here is not range-checked).
FIELD_MINIMUMS: dict[str, tuple[float, str]] = {
    "image_size": (8, "frames of at least 8 px (the SD VAE downsamples 8x)"),
    "epochs": (1, "at least one epoch"),
    "eval_every": (1, "1 or more (epochs between evaluations)"),
    "eval_seed": (0, "a non-negative seed"),
    "history": (1, "at least the current frame"),
    "batch_size": (2, "at least 2 (the policy's BatchNorm needs two samples)"),
    "steps_per_epoch": (0, "0 (a full pass) or more"),
    "upstream_steps_per_epoch": (0, "0 (steps_per_epoch) or more"),
    "upstream_batch_size": (0, "0 (batch_size) or at least 2"),
    "compression_channels": (1, "at least one channel"),
    "policy_hidden": (1, "at least one unit"),
    "policy_layers": (1, "at least one layer"),
    "textual_inversion_steps": (0, "0 or more"),
    "torch_threads": (0, "0 (torch's default) or more"),
    "eval_workers": (1, "at least one worker"),
    "eval_batch": (1, "at least one episode per batch"),
}
#: Per-suite mappings: the smallest value allowed for each suite's entry.
SUITE_FIELDS: dict[str, tuple[int, str]] = {
    "demos": (1, "at least one demonstration"),
    "eval_episodes": (1, "at least one episode"),
    "eval_horizon": (0, "0 (the task's horizon) or more steps"),
}


#: Encoder settings only a profile that loads full-size models reads (where the weights come from; ``hub_id``
#: is not one: SigLIP's tiny build takes its shapes from it).
LOADING_ONLY = ("weights",)


def unread_under(p: Profile, settings) -> list[str]:
    """The encoder ``settings`` (names) that profile ``p`` never reads: LOADING_ONLY ones when it builds tiny
    models with seeded random weights, where they would only change a run's label."""
    return sorted(set(settings) & set(LOADING_ONLY)) if p.model_size == "tiny" else []


#: Profile settings no run's result depends on: the default seed list (a run has its own seed) and the
#: evaluation workers (fixed episode groups, bench/profiles.py above).  Overriding them changes neither a
#: run's label nor whether its record is current.
RESULT_FREE = ("seeds", "eval_workers")


#: Seeds are offset and mixed into 64-bit generator seeds (episode starts, batch orders): keep them below 2**31.
MAX_SEED = 2**31 - 1


def check_seed(value, what: str) -> None:
    """UserError unless ``value`` is one seed (an integer from 0 to ``MAX_SEED``); ``what`` names the setting."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise UserError(f"{what}={value!r} is not a seed", f"give an integer from 0 to {MAX_SEED}")


def bad_seeds(seeds) -> str:
    """'' when ``seeds`` are distinct integers from 0 to ``MAX_SEED``, else what is wrong with them."""
    if any(isinstance(s, bool) or not isinstance(s, int) for s in seeds):
        return "seeds are integers"
    if any(not 0 <= s <= MAX_SEED for s in seeds):
        return f"a seed is outside 0..{MAX_SEED}"
    if len(set(seeds)) != len(seeds):
        return "a seed is named twice"
    return ""


def check_profile(p: Profile, suites=None) -> Profile:
    def bad(key: str, value, rule: str):
        return UserError(f"bad value {value!r} for profile.{key} (profile {p.name!r})", f"give {rule}")

    for key, (least, rule) in FIELD_MINIMUMS.items():
        value = getattr(p, key, None)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise bad(key, value, rule if isinstance(value, int) and not isinstance(value, bool)
                      else f"a whole number: {rule}")
    check_seed(p.eval_seed, "profile.eval_seed")  # episode i starts from eval_seed + i, a simulator seed < 2**32
    if p.upstream_batch_size == 1:
        raise bad("upstream_batch_size", 1, FIELD_MINIMUMS["upstream_batch_size"][1])
    if not isinstance(p.lr, (int, float)) or not p.lr > 0 or p.lr == float("inf"):
        raise bad("lr", p.lr, "a positive learning rate, e.g. 1e-3")
    if not p.seeds or bad_seeds(p.seeds):
        raise bad("seeds", p.seeds, f"distinct integer seeds from 0 to {MAX_SEED}, e.g. 0,1,2")
    from bench.registry import ENCODERS

    for enc, settings in p.encoder_settings.items():
        if enc not in ENCODERS:
            raise unknown_name(f"encoder in profile.encoder_settings (profile {p.name!r}):", enc, ENCODERS.names())
        if not isinstance(settings, dict):
            raise bad(f"encoder_settings[{enc!r}]", settings, 'a mapping of that encoder\'s settings, e.g. {"weights": "PATH"}')
        ignored = unread_under(p, settings)
        if ignored:
            raise bad(f"encoder_settings[{enc!r}]", settings, f"no {ignored[0]!r}: profile {p.name!r} builds tiny "
                      "models with seeded random weights (use a profile that loads weights: small or paper)")
    fields = {f.name for e in ENCODERS for f in dataclasses.fields(e) if f.init and f.name != "name"}
    for key in p.encoder_defaults:  # applied to every encoder that has the setting: one that none has is a typo
        if key not in fields:
            raise unknown_name(f"setting in profile.encoder_defaults (profile {p.name!r}):", key, sorted(fields))
    known = sorted(suites) if suites is not None else None
    for key, (least, rule) in SUITE_FIELDS.items():
        mapping = getattr(p, key)
        for suite, value in mapping.items():
            if known is not None and suite not in known:
                raise UserError(f"unknown suite {suite!r} in profile.{key} (profile {p.name!r})",
                                f"use suites among: {', '.join(known)}")
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                whole = "" if isinstance(value, int) and not isinstance(value, bool) else "a whole number: "
                raise bad(f"{key}[{suite!r}]", value, f"{whole}{rule} for {suite}")
    return p


#: The small profile's backbones: pretrained here by `bench pretrain` (pretraining/, weights/<name>/ with a model
#: card each), loaded by the same code as real weights.  ORCA's DINOv2 slot (dinov2-base) takes dinov2-small,
#: whose width (64) matches the small text encoder's as DINOv2-base's 768 matches SD's.
SMALL_WEIGHTS = {
    "sd15": {"weights": "weights/sd15-small"},
    "sd-vae": {"weights": "weights/sd15-small"},
    "clip": {"weights": "weights/clip-small"},
    "vc1": {"weights": "weights/vc1-small/vc1_small.pth", "resize": 64, "crop": 64},
    "dinov2-base": {"weights": "weights/dinov2-small", "resize": 64, "crop": 64},
    "dinov2-small": {"weights": "weights/dinov2-small", "resize": 64, "crop": 64},
    "siglip": {"weights": "weights/siglip-small"},
    "theia": {"weights": "weights/theia-small"},
}

PROFILES["small"] = Profile(
    name="small",
    # "full": weights are loaded from disk through the real loaders (here: the small pretrained ones).
    model_size="full",
    image_size=64,
    demos={"dmc": 5, "metaworld": 5, "adroit": 2, "libero": 5},
    # Every method gets the same updates at the same batch (no upstream cap): sized by the learnable
    # conditions' step, which runs the U-Net forward and backward (README, "The small profile").
    epochs=30,
    eval_every=10,
    eval_episodes={"dmc": 5, "metaworld": 10, "adroit": 10, "libero": 10},
    history=3,
    batch_size=32,
    steps_per_epoch=20,
    lr=1e-3,
    compression_channels=32,
    torch_threads=1,
    seeds=(0, 1, 2),
    textual_inversion_steps=100,
    encoder_settings=SMALL_WEIGHTS,
)


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise unknown_name("profile", name, PROFILES)
    return PROFILES[name]
