"""MetaWorld v3: five Sawyer manipulation tasks with goal-observable states, scripted experts.

Object and goal positions are drawn from the episode's seed at every reset (CortexBench's setting).  The
camera is the built-in ``corner`` camera (CortexBench's ``top_cap2`` lives in a MetaWorld fork and is not
in the installed package); its frames come out rotated by 180 degrees and are turned upright here.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from bench.registry import TASKS
from suites.base import Expert, MujocoTaskEnv, Obs, TaskEnv, TaskSpec


class MetaWorldEnv(MujocoTaskEnv):
    def __init__(self, spec: "MetaWorldTask"):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        super().__init__(spec)
        self._env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{spec.env_name}-goal-observable"](seed=0)
        self._env.max_path_length = spec.horizon
        self._set_action_bounds(self._env.action_space.low, self._env.action_space.high)
        self.state_dim = int(self._env.observation_space.shape[0])
        self.camera_id()

    def lod_xml(self) -> str:
        # Small frames render decimated robot meshes (vertex work dominates CPU rendering at 64 px).
        return self._env.fullpath

    def _reset(self, seed: int):
        env = self._env
        # Draw object and goal positions from this episode's seed, not from numpy's global state.
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.seed(seed)
        obs, _ = env.reset()
        # MetaWorld moves bodies and goal sites (model.body_pos / site_pos) after its last mj_forward at
        # reset: without this the first frame shows the previous episode's object positions.
        import mujoco

        mujoco.mj_forward(env.model, env.data)
        return obs

    def _advance(self, action: np.ndarray):
        obs, reward, _terminated, _truncated, info = self._env.step(action)
        return obs, reward, info.get("success", 0.0)


class ScriptedExpert(Expert):
    """MetaWorld's own scripted policy for the task (reads the goal-observable state vector)."""

    def __init__(self, policy_class: str):
        module = importlib.import_module("metaworld.policies")
        self.policy_class = policy_class
        self._policy = getattr(module, policy_class)()

    def reset(self, obs: Obs) -> None:
        pass

    def act(self, obs: Obs) -> np.ndarray:
        return np.asarray(self._policy.get_action(obs.state.astype(np.float64)), dtype=np.float32)

    def settings(self):
        return {"kind": "metaworld-scripted", "policy": self.policy_class}


@dataclass(frozen=True)
class MetaWorldTask(TaskSpec):
    suite: ClassVar[str] = "metaworld"
    env_name: str = ""

    def make_env(self) -> MetaWorldEnv:
        return MetaWorldEnv(self)

    def make_expert(self, env: TaskEnv) -> Expert:
        return ScriptedExpert(self.expert["policy"])


def _task(name: str, env_name: str, policy: str, prompt_name: str, caption: str) -> MetaWorldTask:
    return TASKS.register(
        MetaWorldTask(
            name=name,
            env_name=env_name,
            horizon=500,
            camera="corner",
            orientation="rot180",
            proprio_dim=4,
            metric="success_final",
            prompt_name=prompt_name,
            caption=caption,
            expert={"kind": "metaworld-scripted", "policy": policy},
            demo_quality_bar=1.0,
        )
    )


# Text (Simple) names and Text (Caption) sentences: the paper's Table G (appendix), verbatim.
_task("assembly", "assembly-v3", "SawyerAssemblyV3Policy", "assembly",
      "The Sawyer robot arm must pick up the green block and precisely insert it into the center of the "
      "silver ring to complete the assembly.")
_task("bin-picking", "bin-picking-v3", "SawyerBinPickingV3Policy", "bin picking",
      "The Sawyer robot arm must carefully pick a specific target object out of the cluttered red bin and "
      "place it into the empty blue bin.")
_task("button-press-topdown", "button-press-topdown-v3", "SawyerButtonPressTopdownV3Policy", "button press",
      "The Sawyer robot arm must reach out and accurately press the red button on top of the yellow control box.")
_task("drawer-open", "drawer-open-v3", "SawyerDrawerOpenV3Policy", "drawer open",
      "The Sawyer robot arm must grasp the white handle and pull open the light green drawer.")
_task("hammer", "hammer-v3", "SawyerHammerV3Policy", "hammer",
      "The Sawyer robot arm must pick up the red hammer and use it to strike the nail, driving it completely "
      "into the wooden block.")
