"""Resolve a run's typed config from names + overrides, and build its agent from that config alone.

The same ``build_agent`` serves training, evaluation workers and ``bench eval``: a worker rebuilds the
frozen encoder from its config and loads only the trained state.
"""
from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import torch

from bench.config import override, split_sections
from bench.device import place, resolve_device
from bench.errors import UserError
from bench.methods import Method
from bench.policy import Agent, BCPolicy
from bench.profiles import Profile, get_profile
from bench.registry import CONDITIONS, ENCODERS, METHODS, TASKS
from bench.tracking import LoggingConfig

#: Frozen encoders are built with this seed: in the tiny profile their random weights play the part of
#: pretrained weights, the same for every run seed, so cached features are shared across seeds.
FROZEN_ENCODER_SEED = 0
SECTIONS = ("profile", "encoder", "condition", "logging")


@dataclass(frozen=True)
class RunConfig:
    task: Any  # suites.base.TaskSpec
    method: Method
    seed: int
    profile: Profile
    encoder: Any  # encoders.base.EncoderConfig
    condition: Any | None  # conditions.base.ConditionConfig
    #: Where to log (never part of the run's identity: logging does not change results).
    logging: LoggingConfig = LoggingConfig()

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task.name,
            "method": dataclasses.asdict(self.method),
            "seed": self.seed,
            "profile": self.profile.to_dict(),
            "encoder": self.encoder.cache_key(),
            "condition": self.condition.cache_key() if self.condition is not None else None,
        }

    def overrides(self) -> dict[str, Any]:
        """The overrides that rebuild this config from its names (for checkpoints and workers)."""
        out: dict[str, Any] = {}
        base_profile = get_profile(self.profile.name)
        for f in dataclasses.fields(self.profile):
            if getattr(self.profile, f.name) != getattr(base_profile, f.name):
                out[f"profile.{f.name}"] = getattr(self.profile, f.name)
        for f in dataclasses.fields(self.logging):
            if getattr(self.logging, f.name) != getattr(LoggingConfig(), f.name):
                out[f"logging.{f.name}"] = getattr(self.logging, f.name)
        for section, cfg, base in (("encoder", self.encoder, profile_encoder(self.method.encoder, self.profile)),
                                   ("condition", self.condition,
                                    CONDITIONS.get(self.method.condition) if self.method.condition else None)):
            if cfg is None:
                continue
            for f in dataclasses.fields(cfg):
                if f.init and f.name != "name" and getattr(cfg, f.name) != getattr(base, f.name):
                    out[f"{section}.{f.name}"] = getattr(cfg, f.name)
        return out


def profile_encoder(name: str, profile: Profile):
    """The registered encoder config with the profile's ``encoder_defaults`` that it has applied, then the
    profile's ``encoder_settings`` for this encoder name (the small profile's pretrained weights)."""
    enc = ENCODERS.get(name)
    names = {f.name for f in dataclasses.fields(enc) if f.init}
    enc = override(enc, {k: v for k, v in profile.encoder_defaults.items() if k in names}, "profile.encoder_defaults.")
    source = settings_source(name, profile)
    return override(enc, profile.encoder_settings.get(source, {}), f"profile.encoder_settings.{source}.")


def settings_source(name: str, profile: Profile) -> str:
    """Whose ``encoder_settings`` an encoder reads: its own entry, else that of the nearest registered encoder
    of its config class or one it subclasses (an encoder of one's own built on SD 1.5's class reads the small
    profile's SD weights, which fit the classes it loads); else its own name (no settings)."""
    if name in profile.encoder_settings:
        return name
    mro = type(ENCODERS.get(name)).__mro__  # its own class first: another instance of SD15Config reads sd15's
    ranked = sorted((mro.index(type(ENCODERS.get(n))), n) for n in profile.encoder_settings
                    if n in ENCODERS and type(ENCODERS.get(n)) in mro)
    nearest = [n for d, n in ranked if d == ranked[0][0]] if ranked else []
    if not nearest or any(profile.encoder_settings[n] != profile.encoder_settings[nearest[0]] for n in nearest):
        return name  # none, or equally near entries that disagree: no guess (its weights error says what to set)
    return nearest[0]


def get_method(name: str) -> Method:
    """A registered method, or an ad-hoc pairing written ``encoder+condition`` (``sd15+coop``)."""
    if "+" in name and name not in METHODS:
        enc, _, cond = name.partition("+")
        ENCODERS.get(enc)
        if cond not in ("", "none"):
            CONDITIONS.get(cond)
        return Method(name=name, encoder=enc, condition=None if cond in ("", "none") else cond, label=name)
    return METHODS.get(name)


def method_for(encoder: str | None, condition: str | None) -> str:
    """The registered method for an (encoder, condition) pair (``bench run --cond coop``), else ad hoc."""
    encoder = encoder or "sd15"
    for m in METHODS:
        if m.encoder == encoder and m.condition == condition and not m.encoder_options and not m.condition_options \
                and m.finetune == "none":
            return m.name
    return f"{encoder}+{condition or 'none'}"


@contextlib.contextmanager
def _method_says(meth: Method):
    try:
        yield
    except UserError as e:
        module = METHODS.module_of(meth.name)  # "?" for a pairing made on the command line (--cond/--encoder)
        where = f" (registered in {module})" if module != "?" else ""
        raise UserError(f"method {meth.name!r}{where}: {e.problem}", e.fix) from None


def resolve_run(task: str, method: str, seed: int, profile: str | Profile = "tiny",
                overrides: dict[str, Any] | None = None, check_weights: bool = True) -> RunConfig:
    """Names + ``section.key`` overrides -> a typed RunConfig; UserError for anything invalid.
    ``check_weights``: the run is to happen here, so also check its weights exist and, for
    ``profile.device`` "cuda", that this machine has CUDA."""
    spec = TASKS.get(task)
    meth = get_method(method)
    prof = get_profile(profile) if isinstance(profile, str) else profile
    sections = split_sections(overrides or {}, SECTIONS)
    prof = override(prof, sections["profile"], "profile.").validate(suites={t.suite for t in TASKS})
    # "auto" -> the device this machine gives; "cuda" must exist when the run is to happen here.
    prof = dataclasses.replace(prof, device=resolve_device(prof.device, require=check_weights))
    if spec.suite not in prof.demos or spec.suite not in prof.eval_episodes:
        raise UserError(f"profile {prof.name!r} sets no demos/eval_episodes for suite {spec.suite!r}",
                        f"add it, e.g. --set profile.demos='{{\"{spec.suite}\": 5}}'")
    from bench.profiles import unread_under

    ignored = unread_under(prof, sections["encoder"])
    if ignored:
        raise UserError(f"encoder.{ignored[0]} is not read by profile {prof.name!r}, which builds tiny models "
                        "with seeded random weights", "drop it, or use a profile that loads weights "
                        "(--profile small or paper)")
    with _method_says(meth):  # the method's own names and options: errors name the file that wrote them
        ENCODERS.get(meth.encoder)
    enc = profile_encoder(meth.encoder, prof)  # the profile's settings: its own errors
    with _method_says(meth):
        enc = override(enc, meth.encoder_options, "encoder.")
    enc = override(enc, sections["encoder"], "encoder.")
    enc.validate()
    cond = None
    if meth.condition is not None:
        if not type(enc).takes_context:
            raise UserError(f"method {meth.name!r} pairs condition {meth.condition!r} with encoder {enc.name!r}, "
                            "which takes no context", "give the method an SD-based encoder or no condition")
        with _method_says(meth):
            cond = override(CONDITIONS.get(meth.condition), meth.condition_options, "condition.")
        cond = override(cond, sections["condition"], "condition.")
        cond.validate()
    elif sections["condition"]:
        raise UserError(f"method {meth.name!r} has no condition to set {sorted(sections['condition'])} on",
                        "drop the condition.* settings")
    from bench.profiles import MAX_SEED, bad_seeds

    why = bad_seeds([seed if isinstance(seed, bool) else int(seed)])  # int(): numpy integers, as before
    if why:
        raise UserError(f"bad seed {seed!r}: {why}", f"seeds are integers from 0 to {MAX_SEED}")
    if check_weights and prof.model_size == "full":
        report = enc.weights_report()
        if not report.get("found"):
            raise UserError(f"encoder {enc.name!r} has no weights: looked in {report.get('looks_in')}",
                            report.get("fix", f"set {enc.weights_env_var()} or --set encoder.weights=PATH; "
                                              "see `bench weights`; or use --profile tiny"))
    if check_weights:  # the run happens here: it renders (or steps a simulator that may)
        from suites.render import check_gl_setting

        check_gl_setting()
    logging = override(LoggingConfig(), sections["logging"], "logging.").check()
    return RunConfig(spec, meth, int(seed), prof, enc, cond, logging)


#: Frozen encoders built in this process, by everything their build depends on: runs of a sweep worker
#: share one instance (and its traces, encoders/tracing.py) instead of rebuilding it per run.
_FROZEN_ENCODERS: dict[str, Any] = {}


def build_encoder(cfg: RunConfig):
    if cfg.method.finetune == "none":
        from bench.io import stable_hash

        key = stable_hash({"encoder": cfg.encoder.cache_key(), "class": type(cfg.encoder).__name__,
                           "model_size": cfg.profile.model_size, "seed": FROZEN_ENCODER_SEED})
        cached = _FROZEN_ENCODERS.get(key)
        if cached is None:
            cached = _build_encoder(cfg)
            if not any(p.requires_grad for p in cached.parameters()):
                _FROZEN_ENCODERS.clear()  # one at a time: a sweep worker's next group usually needs another
                _FROZEN_ENCODERS[key] = cached
        return place(cached, cfg.profile.device)
    return place(_build_encoder(cfg), cfg.profile.device)


def _build_encoder(cfg: RunConfig):
    encoder = cfg.encoder.build(cfg.profile.model_size, seed=FROZEN_ENCODER_SEED)
    if cfg.method.finetune != "none":
        # Fine-tuning rows (Table 3): unfreeze or insert the trained parts; their init follows the run seed.
        from encoders.finetune import apply_finetune

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            return apply_finetune(encoder, cfg.method.finetune)
    if any(p.requires_grad for p in encoder.parameters()):
        # Trained from scratch with the policy (e.g. the tabula-rasa CNN): initialise from the run seed.
        encoder = cfg.encoder.build(cfg.profile.model_size, seed=cfg.seed)
    return encoder


def build_condition(cfg: RunConfig, encoder, frames: Callable[[], torch.Tensor], cache_dir: str = "",
                    extra: dict | None = None):
    """``extra`` identifies the data a condition may fit beforehand (TADP: demo checksum, frame size); it is
    part of such a condition's cache key, and evaluation workers get the same one."""
    if cfg.condition is None:
        return None
    from bench.cache import cache_root
    from conditions.base import ConditionInputs

    inputs = ConditionInputs(
        task_name=cfg.task.name, prompt_name=cfg.task.prompt_name, caption=cfg.task.caption,
        text=getattr(encoder, "text", None), encoder=encoder, frames=frames,
        model_size=cfg.profile.model_size, seed=cfg.seed,
        textual_inversion_steps=cfg.profile.textual_inversion_steps,
        cache_dir=cache_dir or str(cache_root() / "conditions"), extra=dict(extra or {}), profile=cfg.profile,
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return place(cfg.condition.build(inputs), cfg.profile.device)


def build_agent(cfg: RunConfig, encoder, condition, feature_shape: tuple[int, ...], action_dim: int) -> Agent:
    p = cfg.profile
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        policy = BCPolicy(tuple(feature_shape), p.history, p.history_fusion, cfg.task.proprio_dim, action_dim,
                          p.policy_hidden, p.policy_layers, p.compression_channels)
    agent = Agent(encoder, condition, place(policy, p.device), precision=p.precision)
    return agent.compiled() if p.compile else agent
