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
from suites.base import Expert, MujocoTaskEnv, Obs, TaskEnv, TaskSpec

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
    import yaml

    text = yaml.safe_dump({"benchmark_root": str(pkg), "bddl_files": str(pkg / "bddl_files"),
                           "init_states": str(pkg / "init_files"), "datasets": str(home / "datasets"),
                           "assets": str(assets)})
    if not config.exists() or config.read_text() != text:  # e.g. a venv that moved
        config_dir.mkdir(parents=True, exist_ok=True)
        config.write_text(text)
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


class LiberoEnv(MujocoTaskEnv):
    # After a step, body poses are those of the last substep's start (robosuite's controller runs forward
    # every substep anyway).
    forward_before_render = True

    def __init__(self, spec: "LiberoTask"):
        ll, ControlEnv = _import_libero()
        super().__init__(spec)
        self._wrapper = None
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
        self._set_action_bounds(*self._env.action_spec)
        self._n_gripper = len(self._gripper_commands())
        self.state_dim = int(self._state(self._env._get_observations(force_update=True)).shape[0])
        self.camera_id()
        # robosuite keeps collision geoms in group 0 and hides them from its renderer; MuJoCo's default
        # options draw group 0, so make them transparent (alpha 0 is not drawn; physics ignores rgba).
        self.model.geom_rgba[self.model.geom_group == 0, 3] = 0.0

    @property
    def model(self):
        return self._env.sim.model._model

    @property
    def data(self):
        return self._env.sim.data._data

    @staticmethod
    def _state(o: dict) -> np.ndarray:
        # Proprioception first (joint angles, gripper fingers: LIBERO's policy inputs), then the end
        # effector, velocities and the object poses of the scene.
        parts = [o["robot0_joint_pos"], o["robot0_gripper_qpos"], o["robot0_eef_pos"], o["robot0_eef_quat"],
                 o["robot0_joint_vel"], o["robot0_gripper_qvel"], o["object-state"]]
        return np.concatenate([np.asarray(p, np.float64).ravel() for p in parts]).astype(np.float32)

    def start_state(self, seed: int) -> np.ndarray:
        """The init state (time, qpos, qvel) an episode with this seed starts from."""
        seed = int(seed)
        if seed >= EVAL_SEED_BASE:
            return self._eval_starts[(seed - EVAL_SEED_BASE) % len(self._eval_starts)]
        return self._demo_starts[seed % len(self._demo_starts)]

    def _reset(self, seed: int) -> dict:
        saved = np.random.get_state()
        np.random.seed(seed % 2 ** 32)  # LIBERO's placement sampler draws from numpy's global generator
        try:
            self._wrapper.reset()
        finally:
            np.random.set_state(saved)
        # A hard reset would rebuild the gripper model; ours keeps it, so clear its command integrator.
        self._set_gripper_commands(np.zeros(self._n_gripper))
        self._wrapper.set_init_state(self.start_state(seed))
        for _ in range(SETTLE_STEPS):
            o, *_ = self._env.step(np.zeros(self.action_dim))
        return o

    def _advance(self, action: np.ndarray):
        # LIBERO's step returns its goal check (``_check_success``, the BDDL predicates) as ``done``.
        o, reward, done, _info = self._env.step(action)
        return o, reward, done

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
        return np.concatenate([super().physics_state(), self._gripper_commands()])

    def set_physics_state(self, state: np.ndarray) -> None:
        state = np.asarray(state, dtype=np.float64)
        super().set_physics_state(state[: len(state) - self._n_gripper])
        self._set_gripper_commands(state[len(state) - self._n_gripper:])
        # Predicates set the visual flags (the lit burner), then LIBERO applies them to the model.
        self._env._check_success()
        self._env._post_process()

    def _close_sim(self) -> None:
        if self._wrapper is not None:
            self._env.close()
            self._wrapper = None


# ---------------------------------------------------------------------------------------------------------
# Scripted experts: waypoints for the OSC_POSE controller, planned at reset from the exact object poses.
# A phase moves the gripper's grip site to a target (proportional control on the position delta, the
# start orientation turned by a yaw about the world z axis) with the fingers open (-1) or closed (+1), and
# ends when the target is reached within ``tol`` or after ``steps`` control steps.  After the last phase
# the arm holds still with the fingers open.


@dataclass(frozen=True)
class Phase:
    name: str
    target: object  # callable(env) -> (3,) world position of the grip site
    gripper: float
    tol: float | None
    steps: int
    yaw: float = 0.0


def _body_pos(env, name: str) -> np.ndarray:
    raw = env.raw
    obj = raw.objects_dict.get(name) or raw.fixtures_dict[name]
    return raw.sim.data.body_xpos[raw.sim.model.body_name2id(obj.root_body)].copy()


def _site_pos(env, name: str) -> np.ndarray:
    return env.raw.sim.data.get_site_xpos(name).copy()


def _wrap_half_turn(a: float) -> float:
    """To [-pi/2, pi/2): a parallel-jaw grasp looks the same after half a turn."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


def _closing_angle(env) -> float:
    """World yaw of the fingers' closing axis."""
    import mujoco

    j = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, "gripper0_finger_joint1")
    ax = env.data.xaxis[j]
    return float(np.arctan2(ax[1], ax[0]))


def _pick_place(obj: str, dest: str, grasp_dz: float, place_dz: float, carry: float, yaw: float = 0.0,
                place_yaw: float | None = None, lift: float = 0.15) -> list[Phase]:
    """Above the object, down, close, up to the carry height, over the destination site, down, open, up."""
    place_yaw = yaw if place_yaw is None else place_yaw

    def over(env):
        p = _site_pos(env, dest)
        p[2] += carry
        return p

    def lifted(env):
        p = _body_pos(env, obj)
        p[2] = _site_pos(env, dest)[2] + carry
        return p

    return [
        Phase(f"above {obj}", lambda env: _body_pos(env, obj) + [0, 0, lift], -1, 0.02, 80, yaw),
        Phase("down", lambda env: _body_pos(env, obj) + [0, 0, grasp_dz], -1, 0.01, 60, yaw),
        Phase("grasp", lambda env: _body_pos(env, obj) + [0, 0, grasp_dz], 1, None, 15, yaw),
        Phase("lift", lifted, 1, 0.02, 60, yaw),
        Phase(f"over {dest}", over, 1, 0.02, 100, place_yaw),
        Phase("lower", lambda env: _site_pos(env, dest) + [0, 0, place_dz], 1, 0.015, 60, place_yaw),
        Phase("release", lambda env: _site_pos(env, dest) + [0, 0, place_dz], -1, None, 10, place_yaw),
        Phase("retreat", over, -1, 0.03, 40, place_yaw),
    ]


def _plan_kitchen_3(env, s: dict) -> list[Phase]:
    """Grip the stove knob's fin, turn it about its hinge (the grip follows the arc), let go; then the moka
    pot from above, fingers across its body (a quarter turn: its handle sticks out along y), onto the burner."""
    import mujoco

    m, d = env.model, env.data
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "flat_stove_1_button")
    axis = d.xpos[b].copy()
    fin = axis + d.xmat[b].reshape(3, 3) @ np.asarray(s["knob_fin"], np.float64)
    fin[2] = axis[2] + s["knob_grip_dz"]

    def on_arc(theta):
        c, si = np.cos(theta), np.sin(theta)
        r = fin - axis
        p = axis + np.array([c * r[0] - si * r[1], si * r[0] + c * r[1], r[2]])
        return lambda env: p

    turn, n = s["knob_turn"], s["knob_turn_steps"]
    plan = [Phase("above knob", lambda env: fin + [0, 0, 0.08], -1, 0.015, 80),
            Phase("down to knob", lambda env: fin, -1, 0.008, 60),
            Phase("grip knob", lambda env: fin, 1, None, 12)]
    plan += [Phase(f"turn {k}/{n}", on_arc(turn * k / n), 1, None, 6, turn * k / n) for k in range(1, n + 1)]
    plan += [Phase("let go", on_arc(turn), -1, None, 8, turn),
             Phase("up", lambda env: on_arc(turn)(env) + [0, 0, 0.10], -1, 0.02, 40, turn)]
    return plan + _pick_place("moka_pot_1", "flat_stove_1_cook_region", grasp_dz=0.04, place_dz=0.11, carry=0.25,
                              yaw=_wrap_half_turn(np.pi / 2))


def _plan_living_1(env, s: dict) -> list[Phase]:
    return (_pick_place("alphabet_soup_1", "basket_1_contain_region", grasp_dz=0.0, place_dz=0.10, carry=0.20)
            + _pick_place("cream_cheese_1", "basket_1_contain_region", grasp_dz=0.0, place_dz=0.10, carry=0.20))


def _plan_study_1(env, s: dict) -> list[Phase]:
    """The standing book gripped near its top across its thickness, turned in the air so its thickness
    runs along x (the back compartment is narrow along x), lowered in."""
    import mujoco

    g = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "black_book_1_g1")  # its collision box
    thin = env.data.geom_xmat[g].reshape(3, 3)[:, 0]
    c0 = _closing_angle(env)
    grasp_yaw = _wrap_half_turn(np.arctan2(thin[1], thin[0]) - c0)
    place_yaw = _wrap_half_turn(-c0)
    if abs(place_yaw - grasp_yaw) > np.pi / 2:  # the nearer of the two equivalent wrist angles
        place_yaw += np.pi if place_yaw < grasp_yaw else -np.pi
    return _pick_place("black_book_1", "desk_caddy_1_back_contain_region", grasp_dz=0.10, place_dz=0.10,
                       carry=0.22, yaw=grasp_yaw, place_yaw=place_yaw)


_PLANS = {"kitchen-3": _plan_kitchen_3, "living-1": _plan_living_1, "study-1": _plan_study_1}


class WaypointExpert(Expert):
    def __init__(self, env: LiberoEnv, settings: dict):
        self.env, self._settings = env, dict(settings)
        self.gain, self.rot_gain = float(settings["gain"]), float(settings["rot_gain"])
        self._plan: list[Phase] = []

    def _pose(self):
        from scipy.spatial.transform import Rotation

        o = self.env.raw._get_observations()
        return np.asarray(o["robot0_eef_pos"]), Rotation.from_quat(o["robot0_eef_quat"])  # quat: x, y, z, w

    def reset(self, obs: Obs) -> None:
        self._plan = _PLANS[self._settings["plan"]](self.env, self._settings)
        self._phase, self._t = 0, 0
        self._start_orientation = self._pose()[1]

    def phase(self) -> str:
        return self._plan[self._phase].name if self._phase < len(self._plan) else "done"

    def act(self, obs: Obs) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        a = np.zeros(self.env.action_dim, np.float32)
        if self._phase >= len(self._plan):
            a[-1] = -1.0
            return a
        p = self._plan[self._phase]
        pos, rot = self._pose()
        err = p.target(self.env) - pos
        want = Rotation.from_euler("z", p.yaw) * self._start_orientation
        # OSC_POSE deltas: 1.0 = 5 cm and 0.5 rad (robosuite's osc_pose.json output_max), world frame.
        a[:3] = np.clip(err * self.gain, -1.0, 1.0)
        a[3:6] = np.clip((want * rot.inv()).as_rotvec() * self.rot_gain, -1.0, 1.0)
        a[-1] = p.gripper
        self._t += 1
        if (p.tol is not None and np.linalg.norm(err) < p.tol) or self._t >= p.steps:
            self._phase, self._t = self._phase + 1, 0
        return a

    def settings(self):
        return {"kind": "libero-waypoints", **self._settings}


@dataclass(frozen=True)
class LiberoTask(TaskSpec):
    suite: ClassVar[str] = "libero"
    # robosuite's operational-space controller runs in numpy at every substep; grasps amplify its last bits.
    replay_depends_on_cpu: ClassVar[bool] = True
    #: The BDDL / init-state file stem under libero/libero/{bddl_files,init_files}/libero_10/.
    problem: str = ""
    #: LIBERO's evaluation renders agentview at 128 x 128; frames here come at the profile's image size.
    libero_image_size: int = 128

    def make_env(self) -> LiberoEnv:
        return LiberoEnv(self)

    def make_expert(self, env: TaskEnv) -> Expert:
        return WaypointExpert(env, self.expert)


#: Action = 12 x the position error in metres (saturating at 8.3 cm; one unit asks the controller for 5 cm)
#: and 4 x the orientation error's rotation vector in radians (one unit: 0.5 rad).
_EXPERT = {"kind": "libero-waypoints", "gain": 12.0, "rot_gain": 4.0}


def _task(name: str, problem: str, instruction: str, expert: dict) -> LiberoTask:
    return TASKS.register(LiberoTask(
        name=name, problem=problem, horizon=600, camera="agentview", orientation="none", expert={**_EXPERT, **expert},
        # joint angles (7) and gripper fingers (2): LIBERO's proprioceptive policy inputs.
        proprio_dim=9,
        # LIBERO: an episode succeeds when the goal holds at any step (its evaluation stops there).
        metric="success_steps", success_min_steps=0,
        # The language instruction is the task's text: the BDDL file's (:language ...).
        prompt_name=instruction, caption=instruction,
        demo_quality_bar=1.0,
    ))


_task("libero-kitchen-3", "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
      "turn on the stove and put the moka pot on it",
      # The knob's grip fin sits 1.7 cm off the hinge (knob frame); the burner lights from 0.5 rad.
      {"plan": "kitchen-3", "knob_fin": (0.0014, 0.0174, 0.0), "knob_grip_dz": 0.03, "knob_turn": 1.0,
       "knob_turn_steps": 8})
_task("libero-living-1", "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
      "put both the alphabet soup and the cream cheese box in the basket", {"plan": "living-1"})
_task("libero-study-1", "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
      "pick up the book and place it in the back compartment of the caddy", {"plan": "study-1"})
