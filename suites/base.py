"""The task contract every suite implements.

``TaskSpec`` is the registered, typed description of a task (camera, horizon, proprio slice, metric rule,
expert settings).  ``TaskEnv`` is the thin simulator interface the rest of the harness uses: it exposes the
full physics state, so demonstrations are stored as states and frames can be re-rendered at any size.
"""
from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np


@dataclass
class Obs:
    """What the simulator gives at one step: the low-dimensional state observation (the state-oracle's
    input) and the proprioceptive slice the policy sees beside pixels."""

    state: np.ndarray
    proprio: np.ndarray


@dataclass
class StepInfo:
    success: bool = False


class TaskEnv(abc.ABC):
    """One simulator instance of one task."""

    action_dim: int
    state_dim: int
    proprio_dim: int

    @abc.abstractmethod
    def reset(self, seed: int) -> Obs:
        """Start an episode; the same seed gives the same start state (objects, goals, robot)."""

    @abc.abstractmethod
    def step(self, action: np.ndarray) -> tuple[Obs, float, StepInfo]:
        """Apply ``action`` (clipped to the action bounds) for one control step."""

    @abc.abstractmethod
    def physics_state(self) -> np.ndarray:
        """Full physics state plus mocap targets (see suites.render.physics_state): enough to re-render."""

    @abc.abstractmethod
    def set_physics_state(self, state: np.ndarray) -> None:
        """Restore a state returned by ``physics_state`` (after ``reset`` with the episode's seed)."""

    @abc.abstractmethod
    def render(self, size: int) -> np.ndarray:
        """An upright (size, size, 3) uint8 frame from the task's camera."""

    @property
    @abc.abstractmethod
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        ...

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


MetricRule = Literal["success_final", "success_steps", "return_div10"]


@dataclass(frozen=True)
class TaskSpec:
    """A registered task.  Subclasses add the simulator-specific fields and implement ``make_env``."""

    name: str
    suite: ClassVar[str] = ""
    #: Control steps per episode.
    horizon: int = 500
    #: Camera name (or id) the frames are rendered from.
    camera: str = ""
    #: How frames are turned upright after rendering: "none", "rot180" or "flipud".
    orientation: Literal["none", "rot180", "flipud"] = "none"
    #: Leading entries of the state observation given to the policy as proprioception (0: none).
    proprio_dim: int = 0
    #: "success_final": success flag at the last step; "success_steps": success on more than
    #: ``success_min_steps`` steps; "return_div10": episode return / 10 (DMC normalized score).
    metric: MetricRule = "success_final"
    success_min_steps: int = 0
    #: Task name as the suite spells it (the text-simple prompt) and the paper's Table G caption.
    prompt_name: str = ""
    caption: str = ""
    #: Expert settings (planner or scripted policy); their meaning belongs to the suite's expert.
    expert: dict = field(default_factory=dict, compare=False)
    #: Minimum quality of a demonstration (return for DMC, success otherwise) kept in a demo set.
    demo_quality_bar: float = 0.0

    @abc.abstractmethod
    def make_env(self) -> TaskEnv:
        ...

    def make_expert(self, env: TaskEnv) -> "Expert":
        raise NotImplementedError(f"task {self.name} has no expert")

    def metric_name(self) -> str:
        return "normalized score" if self.metric == "return_div10" else "success rate (%)"

    def metric_rule(self) -> str:
        return {
            "success_final": "100 * success flag at the final step, mean over episodes; best over evaluations",
            "success_steps": f"100 * (success on more than {self.success_min_steps} steps), mean over episodes; best over evaluations",
            "return_div10": "episode return / 10 over the 1000-step episode (100 x return / steps when a profile "
                            "caps the evaluation episode), mean over episodes; best over evaluations",
        }[self.metric]

    def episode_metric(self, rewards: np.ndarray, successes: np.ndarray) -> float:
        """The per-episode number that evaluation averages."""
        if self.metric == "return_div10":
            # DMC rewards lie in [0, 1] per step: return / 10 maps a 1000-step episode onto 0..100; a capped
            # evaluation episode keeps that scale.
            return float(np.sum(rewards)) / 10.0 * (1000 / len(rewards)) if len(rewards) else 0.0
        if self.metric == "success_final":
            return 100.0 * float(bool(successes[-1])) if len(successes) else 0.0
        return 100.0 * float(int(np.sum(successes)) > self.success_min_steps)

    def demo_quality(self, rewards: np.ndarray, successes: np.ndarray) -> float:
        """Quality of a demo compared against ``demo_quality_bar``: return (DMC) or 1/0 success."""
        if self.metric == "return_div10":
            return float(np.sum(rewards))
        return self.episode_metric(rewards, successes) / 100.0

    def describe(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["suite"] = self.suite
        return d


class Expert(abc.ABC):
    """Produces expert actions for the env it was made for; may read the exact simulator state."""

    @abc.abstractmethod
    def reset(self, obs: Obs) -> None:
        ...

    @abc.abstractmethod
    def act(self, obs: Obs) -> np.ndarray:
        ...

    def settings(self) -> dict[str, Any]:
        return {}
