"""Adroit (gymnasium-robotics v1): pen re-orientation and ball relocation with the 24/30-DoF hand, MPC experts.

CortexBench's ``pen-v0`` / ``relocate-v0`` (mj_envs on mujoco-py) are the same models and tasks; the
installed ``AdroitHandPen-v1`` / ``AdroitHandRelocate-v1`` port them to the ``mujoco`` bindings.  Success
follows CortexBench: the env's goal flag (``info["success"]``) on more than 20 (pen) / 25 (relocate) steps.
Frames come from the model's ``vil_camera`` (CortexBench's camera).  Each reset draws the target (pen: target
orientation, a model edit; relocate: ball and target positions, model edits) from the episode's seed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from bench.errors import UserError
from bench.registry import TASKS
from suites.base import Expert, MujocoTaskEnv, TaskEnv, TaskSpec
from suites.mppi import MPCExpert, PlannerSettings, PlanningModel, Problem, SensorRequest


#: The notice gymnasium-robotics 1.2.1-1.4.2 prints to stderr when imported (via farama_notifications):
#: the *Dense-v1* Adroit rewards changed in 1.2.1.  Nothing here uses them: the tasks are the sparse
#: ``AdroitHandPen-v1`` / ``AdroitHandRelocate-v1``, the metric is the goal flag, and the pinned version is
#: in every record.  So this one notice is dropped; any other notice still prints.
_DENSE_REWARD_NOTICE = "AdroitHandRelocateDense-v1, AdroitHandHammerDense-v1, AdroitHandDoorDense-v1 environment's reward functions were updated"


def _import_gymnasium_robotics():
    try:
        from farama_notifications import notifications
    except ImportError:
        notifications = {}
    own = notifications.get("gymnasium_robotics", {})
    for version, text in list(own.items()):
        if isinstance(text, str) and text.startswith(_DENSE_REWARD_NOTICE):
            del own[version]
    import gymnasium_robotics

    return gymnasium_robotics


def _make_gym(env_id: str):
    import gymnasium as gym

    gym.register_envs(_import_gymnasium_robotics())
    # unwrapped: no TimeLimit or order checks, the harness owns the horizon.
    return gym.make(env_id).unwrapped


class AdroitEnv(MujocoTaskEnv):
    # gymnasium leaves positions one physics substep stale after a step.
    forward_before_render = True

    def __init__(self, spec: "AdroitTask"):
        super().__init__(spec)
        self._env = _make_gym(spec.env_id)
        n = int(self._env.action_space.shape[0])
        self._set_action_bounds(np.full(n, -1.0), np.full(n, 1.0))
        self.state_dim = int(self._env.observation_space.shape[0])
        self.camera_id()

    def _reset(self, seed: int):
        obs, _ = self._env.reset(seed=seed)
        return obs

    def _advance(self, action: np.ndarray):
        obs, reward, _terminated, _truncated, info = self._env.step(action)
        return obs, reward, info.get("success", False)

    def _close_sim(self) -> None:
        self._env.close()


_TIPS = ("S_fftip", "S_mftip", "S_rftip", "S_lftip", "S_thtip")
_REQUESTS = {
    "pen": (SensorRequest("plan_obj", "pos", "body", "Object"),
            SensorRequest("plan_goal", "pos", "site", "eps_ball"),
            SensorRequest("plan_obj_top", "pos", "site", "object_top"),
            SensorRequest("plan_obj_bottom", "pos", "site", "object_bottom"),
            SensorRequest("plan_tar_top", "pos", "site", "target_top"),
            SensorRequest("plan_tar_bottom", "pos", "site", "target_bottom"),
            SensorRequest("plan_obj_vel", "linvel", "body", "Object")),
    "relocate": (SensorRequest("plan_obj", "pos", "body", "Object"),
                 SensorRequest("plan_palm", "pos", "site", "S_grasp"),
                 SensorRequest("plan_target", "pos", "site", "target"),
                 *(SensorRequest(f"plan_{t}", "pos", "site", t) for t in _TIPS)),
}
_SHAPING = {"pen": ("drop_penalty", "hold", "still"),
            "relocate": ("reach", "lift", "grasp", "smoothing")}


class AdroitProblem(Problem):
    # gymnasium's MujocoEnv reads xpos after mj_step without a new forward pass: the positions its reward
    # sees are those computed at the start of the last physics step, i.e. the rollout's last sensor row.
    fresh_sensors = False

    def __init__(self, env: AdroitEnv, objective: dict):
        import mujoco

        self.env, self.spec = env, env.spec
        self.kind = env.spec.kind
        unknown = set(objective) - set(_SHAPING[self.kind])
        if unknown:
            raise UserError(f"unknown expert settings {sorted(unknown)} for {env.spec.name}",
                            f"planner settings or one of {list(_SHAPING[self.kind])}")
        self.weights = objective
        u = env.raw
        self.live_model, self.live_data = u.model, u.data
        self.planning = PlanningModel(mujoco.MjSpec.from_file(u.fullpath), self.live_model, _REQUESTS[self.kind])
        self.model = self.planning.model
        self.substeps = int(u.frame_skip)
        self.action_low, self.action_high = env.action_bounds
        self._mean, self._rng = np.asarray(u.act_mean), np.asarray(u.act_rng)
        self._sl = {r.name: self.planning.sensor_slice(r.name) for r in _REQUESTS[self.kind]}
        self._z0 = 0.0

    def episode_start(self) -> None:
        # Per-episode model edits (pen target orientation, ball and target positions) and the actuator
        # gains the env set at construction must be the planning model's too.
        self.planning.sync(self.live_model)
        err = self.planning.check(self.live_model, self.live_data, self.substeps)
        if err != 0.0:
            raise RuntimeError(f"{self.spec.name}: planning model diverges from the live model ({err:.3g})")
        self._z0 = float(self.live_data.xpos[self.env.raw.obj_body_id][2])

    def ctrl(self, actions: np.ndarray) -> np.ndarray:
        return self._mean + np.clip(actions, -1.0, 1.0) * self._rng

    def initial_action(self) -> np.ndarray:
        # Position servos: start from the action that holds the current pose, not from mid-range (which
        # would curl every finger halfway at the first step).
        m, d = self.live_model, self.live_data
        q = d.qpos[m.jnt_qposadr[m.actuator_trnid[:, 0]]]
        return np.clip((q - self._mean) / self._rng, -1.0, 1.0)

    def _s(self, sens, name):
        return sens[..., self._sl[name]]

    def _pen_terms(self, sens):
        u = self.env.raw
        obj = self._s(sens, "plan_obj")
        dist = np.linalg.norm(obj - self._s(sens, "plan_goal"), axis=-1)
        o = (self._s(sens, "plan_obj_top") - self._s(sens, "plan_obj_bottom")) / u.pen_length
        t = (self._s(sens, "plan_tar_top") - self._s(sens, "plan_tar_bottom")) / u.tar_length
        return obj, dist, np.sum(o * t, axis=-1)

    def reward(self, sens: np.ndarray) -> np.ndarray:
        """The env's dense reward (gymnasium-robotics 1.4.2 formulas) on sensor rows."""
        if self.kind == "pen":
            obj, dist, sim = self._pen_terms(sens)
            r = -dist + sim
            r = r + 10.0 * ((dist < 0.075) & (sim > 0.9)) + 50.0 * ((dist < 0.075) & (sim > 0.95))
            return r - 5.0 * (obj[..., 2] < 0.075)
        obj, palm, tgt = self._s(sens, "plan_obj"), self._s(sens, "plan_palm"), self._s(sens, "plan_target")
        goal = np.linalg.norm(obj - tgt, axis=-1)
        r = 0.1 * np.linalg.norm(palm - obj, axis=-1)
        lifted = obj[..., 2] > 0.04
        r = r + lifted * (1.0 - 0.5 * np.linalg.norm(palm - tgt, axis=-1) - 0.5 * goal)
        return r + 10.0 * (goal < 0.1) + 20.0 * (goal < 0.05)

    def success(self, sens: np.ndarray) -> np.ndarray:
        if self.kind == "pen":
            _, dist, sim = self._pen_terms(sens)
            return (dist < 0.075) & (sim > 0.95)
        return np.linalg.norm(self._s(sens, "plan_obj") - self._s(sens, "plan_target"), axis=-1) < 0.1

    def objective(self, sens: np.ndarray, actions: np.ndarray) -> np.ndarray:
        w = self.weights
        if self.kind == "pen":
            obj, dist, _ = self._pen_terms(sens)
            # The short horizon does not see a flung pen fall: keep it at the palm and above its start height.
            r = self.reward(sens) - w.get("hold", 0.0) * dist
            r = r - w.get("drop_penalty", 0.0) * np.maximum(0.0, self._z0 - obj[..., 2])
            r = r - w.get("still", 0.0) * np.linalg.norm(self._s(sens, "plan_obj_vel"), axis=-1)
            return r.sum(axis=1)
        obj, palm, tgt = self._s(sens, "plan_obj"), self._s(sens, "plan_palm"), self._s(sens, "plan_target")
        goal = np.linalg.norm(obj - tgt, axis=-1)
        # The env's dense reward pays +0.1 * palm-ball distance (a sign slip upstream): reach is ours.
        r = -w.get("reach", 3.0) * np.linalg.norm(palm - obj, axis=-1)
        lifted = obj[..., 2] > 0.04
        r = r + lifted * (1.0 - 0.5 * np.linalg.norm(palm - tgt, axis=-1) - 0.5 * goal)
        r = r + 10.0 * (goal < 0.1) + 20.0 * (goal < 0.05)
        r = r + w.get("lift", 0.0) * np.clip(obj[..., 2] - self._z0, 0.0, 0.3)
        if w.get("grasp"):  # fingertips around the ball: a human-like grasp rather than balancing it
            tips = np.stack([self._s(sens, f"plan_{t}") for t in _TIPS], axis=-2)
            r = r - w["grasp"] * np.linalg.norm(tips - obj[..., None, :], axis=-1).mean(axis=-1)
        score = r.sum(axis=1)
        if w.get("smoothing"):
            score = score - w["smoothing"] * np.sum(np.diff(actions, axis=1) ** 2, axis=(1, 2))
        return score


@dataclass(frozen=True)
class AdroitTask(TaskSpec):
    suite: ClassVar[str] = "adroit"
    env_id: str = ""
    #: "pen" or "relocate": which objective the expert plans with.
    kind: str = ""

    def make_env(self) -> AdroitEnv:
        return AdroitEnv(self)

    def make_expert(self, env: TaskEnv) -> Expert:
        _, objective = PlannerSettings.split(self.expert)
        return MPCExpert(AdroitProblem(env, objective), self.expert,
                         describe=lambda: {"rollout": "mujoco.rollout", "sensor_rows": "last-substep"})


def _task(name, env_id, kind, horizon, proprio, min_steps, prompt_name, caption, expert) -> AdroitTask:
    return TASKS.register(AdroitTask(
        name=name, env_id=env_id, kind=kind, horizon=horizon, camera="vil_camera", orientation="none",
        proprio_dim=proprio, metric="success_steps", success_min_steps=min_steps, prompt_name=prompt_name,
        caption=caption, expert=expert, demo_quality_bar=1.0,
    ))


# Text (Simple) names and Text (Caption) sentences: the paper's Table G (appendix), verbatim.
_task("pen", "AdroitHandPen-v1", "pen", 100, 24, 20, "pen",
      "A dexterous robotic hand must twirl a blue pen within its grasp to match the final orientation shown by "
      "the green target pen.",
      {"kind": "mppi", "samples": 32, "horizon": 30, "knot": 5, "sigma": 0.3, "temperature": 0.1,
       "drop_penalty": 50.0})
_task("relocate", "AdroitHandRelocate-v1", "relocate", 200, 30, 25, "relocate",
      "A dexterous robotic hand is tasked with picking up the small blue ball and moving it to the location of "
      "the green target sphere.",
      {"kind": "mppi", "samples": 32, "horizon": 50, "knot": 5, "sigma": 0.3, "temperature": 0.1,
       "reach": 3.0, "lift": 5.0, "grasp": 1.0, "smoothing": 0.5})
