"""LIBERO-Long (libero_10): three of its tasks on LIBERO 0.1.1 / robosuite 1.4.0 / mujoco 3.3.0.

The scene, robot (Panda, OSC_POSE controller at 20 Hz: 7-D delta actions in [-1, 1]) and the success
rule (the BDDL goal predicates, the env's ``_check_success``) are LIBERO's own.  A start is one of
LIBERO's stored init states (MuJoCo ``time, qpos, qvel`` rows, loaded without unpickling code) followed
by LIBERO's five zero-action settling steps, as in its evaluation (``libero/lifelong/metric.py``):

- seeds from ``EVAL_SEED_BASE`` (every profile's ``eval_seed``) on take the pruned init states, LIBERO's
  evaluation set: seed ``EVAL_SEED_BASE + i`` starts from pruned state ``i % 50``;
- other seeds (demonstrations) take the 50 states of the full ``.init`` file that are not in the pruned
  set, ``seed % 50``: demonstrations never start where evaluation does.

Fixtures (stove, caddy, ...) are placed by LIBERO's sampler at reset; it draws from numpy's global
generator, which is seeded with the episode's seed for that call only, so a seed always gives the same
scene.  Episodes last up to 600 steps; success is LIBERO's: the goal holds at any step.

Frames come from the ``agentview`` camera through the harness's own renderer (suites/render.py), so
LIBERO's robosuite renderer is never built.  The burner flame of KITCHEN-3 is a site whose alpha LIBERO
toggles in the model from the knob angle; restoring a state re-derives it (``set_physics_state``).

Importing this module imports nothing of LIBERO: ``make_env`` does, after writing LIBERO's config into
``.cache/libero`` (its import would otherwise prompt with ``input()``) and checking the assets folder
(bench/libero_assets.py).
"""
from __future__ import annotations

import logging
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from bench.errors import UserError
from bench.registry import TASKS
from suites.base import Obs, StepInfo, TaskEnv, TaskSpec
from suites.render import CameraFrames, physics_state, set_physics_state

#: First evaluation seed of every profile (bench.profiles.Profile.eval_seed; a test checks they agree).
EVAL_SEED_BASE = 100_000
#: LIBERO's zero-action steps after setting an init state ("for initial physics simulation").
SETTLE_STEPS = 5
INSTALL_FIX = "run `make libero` (installs libero and robosuite, assembles the assets: scripts/ensure_libero.sh)"


def _import_libero():
    """Import LIBERO without its first-run prompt or asset download; returns (libero.libero, ControlEnv)."""
    from bench import libero_assets

    assets = libero_assets.check()
    home = libero_assets.libero_home()
    try:
        import importlib.util

        spec = importlib.util.find_spec("libero")
    except ValueError:
        spec = None
    if spec is None or importlib.util.find_spec("robosuite") is None:
        raise UserError("LIBERO is not installed (packages libero 0.1.1, robosuite 1.4.0)", INSTALL_FIX)
    pkg = Path(spec.submodule_search_locations[0]) / "libero"
    config_dir = home / "config"
    config = config_dir / "config.yaml"
    if not config.exists():
        import yaml

        config_dir.mkdir(parents=True, exist_ok=True)
        config.write_text(yaml.safe_dump({
            "benchmark_root": str(pkg), "bddl_files": str(pkg / "bddl_files"),
            "init_states": str(pkg / "init_files"), "datasets": str(home / "datasets"), "assets": str(assets)}))
    # LIBERO reads its config from here at import (and prompts on stdin when the file is missing).
    os.environ["LIBERO_CONFIG_PATH"] = str(config_dir)
    # robosuite warns at import that it has no private macro file: it needs none here.
    logging.getLogger("robosuite_logs").addFilter(lambda r: "macro" not in r.getMessage())
    import libero.libero as ll

    # get_assets_path() returns this cached folder; without it LIBERO would fetch assets from the Hub.
    ll._assets_path_cache = str(assets)
    from libero.libero.envs.env_wrapper import ControlEnv

    return ll, ControlEnv


def load_init_states(path: Path) -> np.ndarray:
    """An init-state file: a torch zip holding one float64 numpy array (episodes x (1 + nq + nv)).

    Loaded with ``weights_only=True``: only numpy's array reconstruction is allowed, never other code.
    """
    import torch
    from numpy._core.multiarray import _reconstruct

    if not zipfile.is_zipfile(path):
        raise UserError(f"{path} is not a LIBERO init-state file (a torch zip)", INSTALL_FIX)
    allowed = [(_reconstruct, "numpy.core.multiarray._reconstruct"), np.ndarray, np.dtype,
               type(np.dtype(np.float64))]
    with torch.serialization.safe_globals(allowed):
        states = torch.load(path, weights_only=True)
    if not isinstance(states, np.ndarray) or states.ndim != 2 or states.dtype != np.float64:
        raise UserError(f"{path}: expected a 2-D float64 array, got {type(states).__name__}", INSTALL_FIX)
    return states


def split_starts(full: np.ndarray, pruned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(demonstration starts, evaluation starts): the full file's states outside the pruned set, and the
    pruned set itself."""
    taken = np.array([np.any(np.all(np.isclose(row, pruned), axis=1)) for row in full])
    return full[~taken], pruned


class LiberoEnv(TaskEnv):
    def __init__(self, spec: "LiberoTask"):
        ll, ControlEnv = _import_libero()
        self.spec = spec
        root = Path(ll.__file__).parent
        bddl = root / "bddl_files" / "libero_10" / f"{spec.problem}.bddl"
        init = root / "init_files" / "libero_10" / spec.problem
        for p in (bddl, init.with_suffix(".init"), init.with_suffix(".pruned_init")):
            if not p.exists():
                raise UserError(f"{spec.name}: {p} is missing from the installed libero package", INSTALL_FIX)
        self._demo_starts, self._eval_starts = split_starts(load_init_states(init.with_suffix(".init")),
                                                            load_init_states(init.with_suffix(".pruned_init")))
        # No robosuite renderer or camera observations (frames come from suites.render); hard_reset=False
        # keeps one compiled model for the env's life (a hard reset recompiles the same XML every episode).
        self._wrapper = ControlEnv(bddl_file_name=str(bddl), use_camera_obs=False, has_offscreen_renderer=False,
                                   hard_reset=False, horizon=10 ** 9, ignore_done=True)
        self._env = self._wrapper.env
        if self._wrapper.language_instruction != spec.prompt_name:
            raise RuntimeError(f"{spec.name}: BDDL instruction {self._wrapper.language_instruction!r} "
                               f"is not {spec.prompt_name!r}")
        low, high = self._env.action_spec
        self._bounds = (np.asarray(low, np.float32), np.asarray(high, np.float32))
        self.action_dim = int(low.shape[0])
        self.proprio_dim = spec.proprio_dim
        self._frames: CameraFrames | None = None
        self._n_gripper = len(self._gripper_commands())
        self.state_dim = int(self._state(self._env._get_observations(force_update=True)).shape[0])
        import mujoco

        if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, spec.camera) < 0:
            raise RuntimeError(f"{spec.name}: camera {spec.camera!r} is not in the LIBERO model")
        # robosuite keeps collision geoms in group 0 and hides them from its renderer; MuJoCo's default
        # options draw group 0, so make them transparent (alpha 0 is not drawn; physics ignores rgba).
        self.model.geom_rgba[self.model.geom_group == 0, 3] = 0.0

    @property
    def raw(self):
        return self._env

    @property
    def model(self):
        return self._env.sim.model._model

    @property
    def data(self):
        return self._env.sim.data._data

    @property
    def action_bounds(self):
        return self._bounds

    @staticmethod
    def _state(o: dict) -> np.ndarray:
        # Proprioception first (joint angles, gripper fingers: LIBERO's policy inputs), then the end
        # effector, velocities and the object poses of the scene.
        parts = [o["robot0_joint_pos"], o["robot0_gripper_qpos"], o["robot0_eef_pos"], o["robot0_eef_quat"],
                 o["robot0_joint_vel"], o["robot0_gripper_qvel"], o["object-state"]]
        return np.concatenate([np.asarray(p, np.float64).ravel() for p in parts]).astype(np.float32)

    def _obs(self, o: dict) -> Obs:
        s = self._state(o)
        return Obs(state=s, proprio=s[: self.proprio_dim].copy())

    def start_state(self, seed: int) -> np.ndarray:
        """The init state (time, qpos, qvel) an episode with this seed starts from."""
        seed = int(seed)
        if seed >= EVAL_SEED_BASE:
            return self._eval_starts[(seed - EVAL_SEED_BASE) % len(self._eval_starts)]
        return self._demo_starts[seed % len(self._demo_starts)]

    def reset(self, seed: int) -> Obs:
        saved = np.random.get_state()
        np.random.seed(int(seed) % 2 ** 32)  # LIBERO's placement sampler draws from numpy's global generator
        try:
            self._wrapper.reset()
        finally:
            np.random.set_state(saved)
        # A hard reset would rebuild the gripper model; ours keeps it, so clear its command integrator.
        self._set_gripper_commands(np.zeros(self._n_gripper))
        self._wrapper.set_init_state(self.start_state(seed))
        for _ in range(SETTLE_STEPS):
            o, *_ = self._env.step(np.zeros(self.action_dim))
        return self._obs(o)

    def step(self, action: np.ndarray):
        low, high = self._bounds
        action = np.clip(np.asarray(action, dtype=np.float64), low, high)
        o, reward, _done, _info = self._env.step(action)
        return self._obs(o), float(reward), StepInfo(success=bool(self._env._check_success()))

    # robosuite's Panda gripper integrates sign(action) into a command it keeps outside MuJoCo
    # (``gripper.current_action``): it is part of the state, so stepping on from a restored state is exact.
    # It starts as one value and becomes one per finger actuator after the first step (broadcasting).
    def _gripper_commands(self) -> np.ndarray:
        return np.concatenate([np.broadcast_to(np.asarray(r.gripper.current_action, np.float64),
                                               (len(r.gripper.actuators),)) for r in self._env.robots])

    def _set_gripper_commands(self, values: np.ndarray) -> None:
        i = 0
        for r in self._env.robots:
            n = len(r.gripper.actuators)
            r.gripper.current_action = np.array(values[i: i + n], dtype=np.float64)
            i += n

    def physics_state(self) -> np.ndarray:
        return np.concatenate([physics_state(self.model, self.data), self._gripper_commands()])

    def set_physics_state(self, state: np.ndarray) -> None:
        state = np.asarray(state, dtype=np.float64)
        set_physics_state(self.model, self.data, state[: len(state) - self._n_gripper])
        self._set_gripper_commands(state[len(state) - self._n_gripper:])
        # Predicates set the visual flags (the lit burner), then LIBERO applies them to the model.
        self._env._check_success()
        self._env._post_process()

    def render(self, size: int) -> np.ndarray:
        import mujoco

        # After a step, body poses are those of the last substep's start; recompute them so a live frame
        # equals one re-rendered from the stored state (robosuite's controller runs forward every substep
        # anyway: the dynamics that follow do not change).
        mujoco.mj_forward(self.model, self.data)
        if self._frames is None:
            self._frames = CameraFrames(self.model, self.data, self.spec.camera, self.spec.orientation)
        return self._frames.render(size)

    def close(self) -> None:
        if self._frames is not None:
            self._frames.close()
            self._frames = None
        if self._wrapper is not None:
            self._env.close()
            self._wrapper = None


@dataclass(frozen=True)
class LiberoTask(TaskSpec):
    suite: ClassVar[str] = "libero"
    #: The BDDL / init-state file stem under libero/libero/{bddl_files,init_files}/libero_10/.
    problem: str = ""
    #: LIBERO's evaluation renders agentview at 128 x 128; frames here come at the profile's image size.
    libero_image_size: int = 128

    def make_env(self) -> LiberoEnv:
        return LiberoEnv(self)


def _task(name: str, problem: str, instruction: str) -> LiberoTask:
    return TASKS.register(LiberoTask(
        name=name, problem=problem, horizon=600, camera="agentview", orientation="none",
        # joint angles (7) and gripper fingers (2): LIBERO's proprioceptive policy inputs.
        proprio_dim=9,
        # LIBERO: an episode succeeds when the goal holds at any step (its evaluation stops there).
        metric="success_steps", success_min_steps=0,
        # The language instruction is the task's text: the BDDL file's (:language ...).
        prompt_name=instruction, caption=instruction,
        demo_quality_bar=1.0,
    ))


_task("libero-kitchen-3", "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
      "turn on the stove and put the moka pot on it")
_task("libero-living-1", "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
      "put both the alphabet soup and the cream cheese box in the basket")
_task("libero-study-1", "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
      "pick up the book and place it in the back compartment of the caddy")
