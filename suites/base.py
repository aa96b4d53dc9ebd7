"""The task contract every suite implements.

``TaskSpec`` is the registered, typed description of a task (camera, horizon, proprio slice, metric rule,
expert settings).  ``TaskEnv`` is the thin simulator interface the rest of the harness uses: it exposes the
full physics state, so demonstrations are stored as states and frames can be re-rendered at any size.
``MujocoTaskEnv`` is that interface's shared implementation over one MuJoCo (model, data); a suite
supplies only how its simulator is reached, reset and stepped.
"""
from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from suites.render import CameraFrames, physics_state, set_physics_state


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


class MujocoTaskEnv(TaskEnv):
    """The plumbing every suite shares: observation packing (float32 state, proprio = its leading
    ``spec.proprio_dim`` entries), action clipping to the bounds, physics state get/set
    (suites.render.physics_state), frames from the task's camera and orientation (suites.render.CameraFrames,
    made on first use), close.

    A suite implements ``_reset`` (seeding; returns the simulator's raw observation) and ``_advance`` (one
    control step: raw observation, reward, success).  It overrides ``model`` / ``data`` where its MuJoCo
    structs are not ``env.model`` / ``env.data``, ``_state`` where the raw observation is not already the
    state vector, ``lod_xml`` to render small frames from decimated meshes, ``_close_sim`` to release the
    simulator, and sets ``forward_before_render`` where positions are stale after a step.  Its constructor
    calls ``super().__init__(spec)``, builds the simulator as ``self._env``, calls ``_set_action_bounds``
    and sets ``state_dim``.
    """

    #: Recompute positions (mj_forward) before a frame, for simulators that leave them one physics substep
    #: stale after a step: a live frame then equals one re-rendered from the stored state (a forward pass
    #: does not change the dynamics that follow).
    forward_before_render: ClassVar[bool] = False

    def __init__(self, spec: "TaskSpec"):
        self.spec = spec
        self.proprio_dim = spec.proprio_dim
        self._env: Any = None
        self._frames: CameraFrames | None = None

    # -- what a suite supplies -------------------------------------------------------------------------
    @property
    def model(self):
        """The simulator's ``mujoco.MjModel`` (default: gymnasium's MujocoEnv layout, ``env.model``)."""
        return self._env.model

    @property
    def data(self):
        """The simulator's ``mujoco.MjData`` (default: ``env.data``)."""
        return self._env.data

    @abc.abstractmethod
    def _reset(self, seed: int) -> Any:
        """Reset the simulator to the start this seed gives; returns its raw observation."""

    @abc.abstractmethod
    def _advance(self, action: np.ndarray) -> tuple[Any, float, bool]:
        """One control step with an action already clipped (float64): (raw observation, reward, success)."""

    def _state(self, raw: Any) -> np.ndarray:
        """The state observation vector in a raw observation (default: the raw observation is that vector)."""
        return raw

    def lod_xml(self) -> str | None:
        """The XML the model was compiled from, for suites whose small frames render decimated meshes
        (suites.mesh_lod); None renders the simulator's own model at every size."""
        return None

    def _close_sim(self) -> None:
        """Release the simulator (after the renderers are closed)."""

    # -- shared ----------------------------------------------------------------------------------------
    @property
    def raw(self):
        """The suite's own env object (its extra fields: MetaWorld's ``fullpath``, Adroit's ``act_mean``...)."""
        return self._env

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._bounds

    def _set_action_bounds(self, low, high) -> None:
        self._bounds = (np.array(low, dtype=np.float32), np.array(high, dtype=np.float32))
        self.action_dim = int(self._bounds[0].shape[0])

    def camera_id(self) -> int:
        """The task camera's id in the model; a camera the installed model lacks is an error."""
        import mujoco

        cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, self.spec.camera)
        if cam < 0:
            raise RuntimeError(f"{self.spec.name}: camera {self.spec.camera!r} is not in the installed model")
        return cam

    def _obs(self, raw: Any) -> Obs:
        s = np.asarray(self._state(raw), dtype=np.float32)
        return Obs(state=s, proprio=s[: self.proprio_dim].copy())

    def reset(self, seed: int) -> Obs:
        return self._obs(self._reset(int(seed)))

    def step(self, action: np.ndarray) -> tuple[Obs, float, StepInfo]:
        low, high = self._bounds
        raw, reward, success = self._advance(np.clip(np.asarray(action, dtype=np.float64), low, high))
        return self._obs(raw), float(reward), StepInfo(success=bool(success))

    def physics_state(self) -> np.ndarray:
        return physics_state(self.model, self.data)

    def set_physics_state(self, state: np.ndarray) -> None:
        set_physics_state(self.model, self.data, state)

    def render(self, size: int) -> np.ndarray:
        if self.forward_before_render:
            import mujoco

            mujoco.mj_forward(self.model, self.data)
        if self._frames is None:
            self._frames = CameraFrames(self.model, self.data, self.spec.camera, self.spec.orientation,
                                        lod_xml=self.lod_xml())
        return self._frames.render(size)

    def close(self) -> None:
        if self._frames is not None:
            self._frames.close()
            self._frames = None
        self._close_sim()


MetricRule = Literal["success_final", "success_steps", "return_div10"]


@dataclass(frozen=True)
class TaskSpec:
    """A registered task.  Subclasses add the simulator-specific fields and implement ``make_env``."""

    name: str
    suite: ClassVar[str] = ""
    #: Whether a replay's last bits depend on the CPU's float kernels (numpy's BLAS picks AVX-512 or AVX2 code
    #: by CPU): a controller written in numpy (robosuite's, LIBERO) does; plain MuJoCo suites replay exactly.
    replay_depends_on_cpu: ClassVar[bool] = False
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
