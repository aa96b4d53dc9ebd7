"""Import LIBERO's official hdf5 demonstrations (``<task>_demo.hdf5``) into the imported-demo layout.

LIBERO's files (robomimic layout): ``data`` with attributes ``problem_info`` (JSON; its
``language_instruction`` names the task) and ``env_args``; groups ``data/demo_<i>`` holding ``actions``
(T, 7), ``states`` (T, 1 + nq + nv: MuJoCo time, qpos, qvel), ``rewards``, ``dones`` and ``obs/`` with
``agentview_rgb`` (T, 128, 128, 3) uint8, ``joint_states`` (T, 7), ``gripper_states`` (T, 2).

The result has the layout of suites/cortexbench.py (``data/demos/imported/<task>.npz``, read with
``load_imported``): images kept, turned upright; ``observations`` are this suite's state vector
(suites/libero.py), recomputed from each stored MuJoCo state in the installed simulator; ``proprio`` is
LIBERO's joint and gripper states.  LIBERO wrote its frames in OpenGL row order (``macros_image_convention``
"opengl"); which flip makes them upright is not taken on trust: the first frame of the file is compared
with this bench's own render of the first stored state (as tests/test_suites.py checks a camera), and the
closest of none / vertical flip / half turn is used, or the import stops when none is close.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from bench.errors import UserError

FIX = "give LIBERO's <task>_demo.hdf5 for this task (libero_10)"
#: Mean grey-level distance of 8x8 thumbnails under which a stored frame counts as this bench's view.
MAX_THUMB_DISTANCE = 20.0
_FLIPS = {"none": lambda a: a, "flipud": lambda a: a[..., ::-1, :, :], "rot180": lambda a: a[..., ::-1, ::-1, :]}


def _thumb(img: np.ndarray, n: int = 8) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(img).convert("L").resize((n, n), Image.BILINEAR), np.float64)


def choose_flip(stored: np.ndarray, rendered: np.ndarray) -> tuple[str, dict[str, float]]:
    """The flip that makes ``stored`` (H, W, 3) look like ``rendered`` (any size), and all distances."""
    ref = _thumb(rendered)
    d = {k: float(np.abs(_thumb(np.ascontiguousarray(f(stored))) - ref).mean()) for k, f in _FLIPS.items()}
    return min(d, key=d.get), d


def _read(path: Path, task) -> tuple[list[dict], dict]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise UserError(f"{path} is not an hdf5 file: {e}", FIX) from e
    with f:
        if "data" not in f:
            raise UserError(f"{path} has no 'data' group", FIX)
        data = f["data"]
        try:
            info = json.loads(data.attrs.get("problem_info", "{}") or "{}")
        except (TypeError, ValueError) as e:
            raise UserError(f"{path}: data.attrs['problem_info'] is not JSON ({e})", FIX) from e
        if not isinstance(info, dict):
            raise UserError(f"{path}: data.attrs['problem_info'] is not a JSON object", FIX)
        said = str(info.get("language_instruction", "")).strip()
        if said != task.prompt_name:
            raise UserError(f"{path} holds {said!r}, not {task.name} ({task.prompt_name!r})",
                            "import the file under the task it was recorded on (--task)")
        odd = [k for k in data if k.startswith("demo_") and not k[5:].isdigit()]
        if odd:
            raise UserError(f"{path}: group data/{odd[0]} is not named demo_<number>", FIX)
        names = sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise UserError(f"{path} holds no data/demo_<i> groups", FIX)
        demos = []
        for k in names:
            g = data[k]
            missing = [x for x in ("actions", "states", "obs/agentview_rgb", "obs/joint_states", "obs/gripper_states")
                       if x not in g]
            if missing:
                raise UserError(f"{path}: {k} lacks {missing}", FIX)
            arrays = {x: np.asarray(g[x]) for x in ("actions", "states", "obs/agentview_rgb", "obs/joint_states",
                                                    "obs/gripper_states")}
            t = arrays["actions"].shape[0] if arrays["actions"].ndim else 0
            dims = {"actions": 2, "states": 2, "obs/agentview_rgb": 4, "obs/joint_states": 2, "obs/gripper_states": 2}
            for x, nd in dims.items():  # shapes first: the environment is only built once they hold
                a = arrays[x]
                if a.ndim != nd or len(a) != t or t == 0 or not np.issubdtype(a.dtype, np.number):
                    raise UserError(f"{path}: {k}/{x} is {a.dtype} {a.shape}; expected {nd} dimensions of numbers with "
                                    f"the actions' {t} steps first", FIX)
            bad = [x for x, a in arrays.items() if a.dtype.kind in "fc" and not np.isfinite(a).all()]
            if bad:
                raise UserError(f"{path}: {k}/{bad[0]} holds NaN or infinite values", FIX)
            rgb = arrays["obs/agentview_rgb"]
            if rgb.dtype != np.uint8 or rgb.shape[-1] != 3:
                raise UserError(f"{path}: {k}/obs/agentview_rgb is {rgb.dtype} {rgb.shape}; expected uint8 RGB "
                                "frames (T, H, W, 3)", FIX)
            demos.append({"name": k, "actions": arrays["actions"].astype(np.float32),
                          "states": arrays["states"].astype(np.float64),
                          "rewards": np.asarray(g["rewards"], np.float32) if "rewards" in g else None,
                          "images": arrays["obs/agentview_rgb"],
                          "proprio": np.concatenate([arrays["obs/joint_states"].astype(np.float32),
                                                     arrays["obs/gripper_states"].astype(np.float32)], axis=1)})
        return demos, {"problem_info": info, "env_args": data.attrs.get("env_args", "")}


def import_hdf5(file: str | Path, task_name: str):
    """Read LIBERO's hdf5 for ``task_name`` and store it under data/demos/imported/ (an ``ImportedDemos``)."""
    from bench.io import arrays_checksum, save_npz, write_json
    from bench.provenance import package_versions
    from bench.registry import TASKS
    from suites.cortexbench import FORMAT_VERSION, ImportedDemos, imported_path

    task = TASKS.get(task_name)
    if task.suite != "libero":
        raise UserError(f"{task_name} is not a LIBERO task", "LIBERO hdf5 files import into libero-* tasks")
    file = Path(file)
    if not file.is_file():
        raise UserError(f"no file at {str(file)!r}", FIX)
    demos, attrs = _read(file, task)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("images", "actions", "rewards", "observations", "proprio")}
    lengths = []
    with task.make_env() as env:
        flip = None
        for d in demos:
            t = d["actions"].shape[0]
            if d["actions"].shape[1] != env.action_dim:
                raise UserError(f"{file}: {d['name']} actions have {d['actions'].shape[1]} dimensions, "
                                f"{task_name} has {env.action_dim}", FIX)
            if d["states"].shape != (t, 1 + env.model.nq + env.model.nv):
                raise UserError(f"{file}: {d['name']} states are {d['states'].shape}, this model needs "
                                f"({t}, {1 + env.model.nq + env.model.nv})", FIX)
            env.reset(0)  # the scene's fixtures; each stored state then sets every joint
            obs = []
            for s in d["states"]:
                env.raw.sim.set_state_from_flattened(s)
                env.raw.sim.forward()
                obs.append(env._state(env.raw._get_observations(force_update=True)))
                if flip is None:
                    flip, dist = choose_flip(d["images"][0], env.render(d["images"].shape[1]))
                    if dist[flip] > MAX_THUMB_DISTANCE:
                        raise UserError(f"{file}: the stored frames do not show this bench's agentview "
                                        f"(thumbnail distances {dist})", FIX)
            cols["images"].append(np.ascontiguousarray(_FLIPS[flip](d["images"])))
            cols["actions"].append(d["actions"])
            cols["rewards"].append(d["rewards"] if d["rewards"] is not None else np.zeros(t, np.float32))
            cols["observations"].append(np.stack(obs).astype(np.float32))
            cols["proprio"].append(d["proprio"])
            lengths.append(t)
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    arrays["lengths"] = np.asarray(lengths, dtype=np.int64)
    raw = file.read_bytes()
    meta = {"task": task_name, "suite": task.suite, "format": FORMAT_VERSION, "source": str(file),
            "source_kind": "libero-hdf5", "source_sha256": hashlib.sha256(raw).hexdigest(),
            "episodes": len(lengths), "image_shape": list(arrays["images"].shape[1:]), "fields": sorted(arrays),
            "image_flip": flip, "language_instruction": attrs["problem_info"].get("language_instruction"),
            "returns": [float(r.sum()) for r in cols["rewards"]], "checksum": arrays_checksum(arrays),
            "versions": package_versions()}
    path = imported_path(task_name)
    save_npz(path, arrays)
    write_json(path.with_suffix(".json"), meta)
    return ImportedDemos(task_name, arrays, meta)
