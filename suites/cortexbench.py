"""Import official CortexBench demonstration pickles without running code from them.

CortexBench ships one pickle per task: a list of paths, each a dict with ``images`` (T, H, W, 3) uint8,
``actions`` (T, A), ``rewards`` (T,), ``observations`` (T, D), ``env_infos`` (``internal_state`` for DMC,
``proprio`` for Adroit, ``gripper_proprio`` for MetaWorld) and, for Adroit, ``init_state_dict``.  A pickle
can run arbitrary code when loaded, so it is read by ``SafeUnpickler``, which reconstructs only numpy
arrays and plain builtin containers and refuses every other global by name.

Stored layout (``data/demos/imported/<task>.npz``, one ``.json`` beside it), episodes concatenated:

  ``lengths`` (E,) int64          steps per episode; episode e is rows sum(lengths[:e]) ... + lengths[e]
  ``images`` (N, H, W, 3) uint8    the frames (they cannot be re-rendered: no simulator states)
  ``actions`` (N, A) float32, ``rewards`` (N,) float32, ``observations`` (N, D) float32
  ``proprio`` (N, P) float32       present when the paths carry proprioception (Adroit, MetaWorld)
  ``internal_state`` (N, S) float64  DMC physics states, when present
  ``init_<key>`` (E, ...)          Adroit ``init_state_dict`` entries, when present

Read them with ``load_imported(task)`` (an ``ImportedDemos``; ``.episode(e)`` gives one episode's slices).
"""
from __future__ import annotations

import hashlib
import io
import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import UserError
from bench.io import arrays_checksum, save_npz, write_json

FORMAT_VERSION = 1

# (module, name) pairs a CortexBench pickle needs: numpy array/scalar/dtype reconstruction and plain builtins.
_NUMPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
}
_BUILTINS = {"dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "bool", "str", "bytes",
             "bytearray", "slice", "range"}
# dm_control observation dicts; protocol-2 pickles encode bytes through _codecs.encode (a pure function).
_OTHER = {("collections", "OrderedDict"), ("_codecs", "encode")}


#: Bytes the callables a pickle may call can allocate from a size they are given (``bytearray(N)``,
#: ``list(range(N))``, an array of shape N), beyond the size of the pickle itself: arrays and strings a
#: real demo file holds are copies of bytes in the file, so a CortexBench pickle needs almost none of it.
ALLOCATION_SLACK = 64 << 20


class _Budget:
    """Bytes that calls made by the pickle may still allocate; refuses a call before it allocates."""

    def __init__(self, total: int):
        self.left = int(total)

    def spend(self, nbytes: int, what: str) -> None:
        if nbytes > self.left:
            raise UserError(f"the pickle asks {what} to allocate {nbytes:,} bytes, more than the file could "
                            f"hold ({self.left:,} left of the allowance)",
                            "this is not a CortexBench demonstration file (or it was tampered with)")
        self.left -= nbytes


def _length(x: Any) -> int:
    if isinstance(x, bool):
        return 0
    if isinstance(x, int):
        return x
    try:
        return len(x)
    except TypeError:
        return 0  # not sized: an iterator of allowed objects is bounded by the pickle itself


class _Bounded:
    """An allowed callable whose allocation is charged to the budget before it runs."""

    def __init__(self, fn, budget: _Budget, cost):
        self.fn, self.budget, self.cost = fn, budget, cost

    def __call__(self, *args, **kwargs):
        args = tuple(a.fn if isinstance(a, _Bounded) else a for a in args)
        self.budget.spend(max(0, int(self.cost(*args, **kwargs))), getattr(self.fn, "__name__", "a call"))
        return self.fn(*args, **kwargs)


def _sequence_cost(*args, **kwargs) -> int:  # bytearray(N), bytes(N), list(range(N)), set(...), ...
    return 8 * sum(_length(a) for a in args) if args else 0


def _bytes_cost(*args, **kwargs) -> int:
    return _length(args[0]) if args and not isinstance(args[0], str) else sum(len(a) for a in args if isinstance(a, str))


def _array_cost(subtype=None, shape=(), dtype=None, *rest, **kwargs) -> int:  # _reconstruct, ndarray(shape)
    import numpy as _np

    dims = shape if isinstance(shape, (tuple, list)) else (shape,)
    n = 1
    for d in dims:
        n *= max(0, int(d))
    try:
        itemsize = _np.dtype(dtype if dtype is not None else float).itemsize
    except TypeError:
        itemsize = 8
    return n * max(1, itemsize)


def _scalar_cost(dtype=None, *rest, **kwargs) -> int:
    return int(getattr(dtype, "itemsize", 0) or 0)


_COSTS = {"bytearray": _bytes_cost, "bytes": _bytes_cost, "str": lambda *a, **k: 4 * sum(_length(x) for x in a[:1]),
          "list": _sequence_cost, "tuple": _sequence_cost, "set": _sequence_cost, "frozenset": _sequence_cost,
          "dict": _sequence_cost, "_reconstruct": lambda subtype, shape, dtype, *r: _array_cost(subtype, shape, dtype),
          "ndarray": lambda shape=(), dtype=float, *r, **k: _array_cost(None, shape, dtype),
          "scalar": _scalar_cost}


class SafeUnpickler(pickle.Unpickler):
    """Unpickler that resolves only numpy array reconstruction and plain builtins, each allocation they
    make from a size in the file charged to a budget (the file's size plus ``ALLOCATION_SLACK``)."""

    def __init__(self, file, budget: int | None = None):
        super().__init__(file)
        self.budget = _Budget(ALLOCATION_SLACK if budget is None else budget)

    def find_class(self, module: str, name: str) -> Any:
        fn = self._resolve(module, name)
        cost = _COSTS.get(name)
        return _Bounded(fn, self.budget, cost) if cost is not None else fn

    def _resolve(self, module: str, name: str) -> Any:
        if module == "__builtin__":  # how protocol <= 2 names builtins (the default unpickler maps it too)
            module = "builtins"
        if (module, name) in _NUMPY_GLOBALS:
            import importlib

            # Pickles from numpy 1.x name numpy.core, numpy 2 names numpy._core: resolve whichever exists.
            tail = module.split(".", 2)[2] if module.count(".") >= 2 else ""
            for mod in ([f"numpy._core.{tail}", f"numpy.core.{tail}"] if tail else [module]):
                try:
                    return getattr(importlib.import_module(mod), name)
                except (ImportError, AttributeError):
                    continue
        if module == "builtins" and name in _BUILTINS:
            import builtins

            return getattr(builtins, name)
        if (module, name) in _OTHER:
            import importlib

            return getattr(importlib.import_module(module), name)
        raise UserError(
            f"refused to load global '{module}.{name}' from the pickle: only numpy arrays and plain builtins are allowed",
            "this is not a CortexBench demonstration file (or it was tampered with); do not load it with pickle",
        )


def _check_declared_sizes(data: bytes) -> None:
    """Walk the opcodes without running them: every length the file declares (BINBYTES8, BYTEARRAY8, ...)
    must be backed by that many bytes.  The C unpickler allocates a declared length before reading it, so a
    20-byte file declaring 8 GB would otherwise allocate 8 GB first."""
    import pickletools

    try:
        for _ in pickletools.genops(io.BytesIO(data)):
            pass
    except Exception as e:  # noqa: BLE001 - truncated data, a length past the end, an unknown opcode
        raise UserError(f"could not read the pickle: {type(e).__name__}: {e}",
                        "check that the file is a complete CortexBench .pickle") from e


def safe_load(data: bytes) -> Any:
    _check_declared_sizes(data)
    try:
        return SafeUnpickler(io.BytesIO(data), budget=len(data) + ALLOCATION_SLACK).load()
    except UserError:
        raise
    except Exception as e:  # noqa: BLE001 - truncated or corrupt pickle
        raise UserError(f"could not read the pickle: {type(e).__name__}: {e}",
                        "check that the file is a complete CortexBench .pickle") from e


def imported_dir() -> Path:
    from suites.demos import demos_dir

    return demos_dir() / "imported"


def imported_path(task: str) -> Path:
    return imported_dir() / f"{task}.npz"


@dataclass
class ImportedDemos:
    task: str
    arrays: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)

    @property
    def lengths(self) -> np.ndarray:
        return self.arrays["lengths"]

    def __len__(self) -> int:
        return int(len(self.lengths))

    def episode(self, e: int) -> dict[str, np.ndarray]:
        start = int(self.lengths[:e].sum())
        sl = slice(start, start + int(self.lengths[e]))
        out = {k: v[sl] for k, v in self.arrays.items() if k != "lengths" and not k.startswith("init_")}
        out.update({k: v[e] for k, v in self.arrays.items() if k.startswith("init_")})
        return out


def _as_array(path_i: int, key: str, value: Any, ndim: int | None = None) -> np.ndarray:
    a = np.asarray(value)
    if a.dtype == object:
        raise UserError(f"path {path_i}: {key!r} is not a numeric array", "the file is not in CortexBench's format")
    if ndim is not None and a.ndim != ndim:
        raise UserError(f"path {path_i}: {key!r} has shape {a.shape}, expected {ndim} dimensions",
                        "the file is not in CortexBench's format")
    if a.dtype.kind in "fc" and not np.isfinite(a).all():  # a NaN action would train a NaN policy, recorded ok
        raise UserError(f"path {path_i}: {key!r} holds NaN or infinite values",
                        "import a file of finite demonstrations")
    return a


def convert_paths(paths: Any, action_dim: int | None = None) -> dict[str, np.ndarray]:
    """CortexBench paths -> the stored arrays (see the module docstring); raises UserError on bad input."""
    if not isinstance(paths, list) or not paths:
        raise UserError("the pickle does not hold a non-empty list of paths", "give a CortexBench demo .pickle")
    cols: dict[str, list[np.ndarray]] = {}
    lengths = []
    for i, p in enumerate(paths):
        if not isinstance(p, dict):
            raise UserError(f"path {i} is a {type(p).__name__}, not a dict", "give a CortexBench demo .pickle")
        missing = [k for k in ("images", "actions", "rewards", "observations") if k not in p]
        if missing:
            raise UserError(f"path {i} lacks {missing}", "give a CortexBench demo .pickle")
        images = _as_array(i, "images", p["images"], 4)
        if images.dtype != np.uint8 or images.shape[-1] != 3 or min(images.shape[:3]) < 1 or min(images.shape[1:3]) < 8:
            raise UserError(f"path {i}: images are {images.dtype} {images.shape}, expected (T, H, W, 3) uint8",
                            "give a CortexBench demo .pickle")
        actions = _as_array(i, "actions", p["actions"], 2)
        t = actions.shape[0]
        if t == 0 or len(images) != t:
            raise UserError(f"path {i}: {len(images)} images and {t} actions", "every step needs one image and one "
                            "action (CortexBench's layout)")

        def per_step(key: str, value, dtype) -> np.ndarray:
            a = _as_array(i, key, value)
            if a.size % t or a.ndim == 0 or len(a) != t:
                raise UserError(f"path {i}: {key!r} has shape {a.shape}, not one row per each of the {t} steps",
                                "the file is not in CortexBench's format")
            return a.reshape(t, -1).astype(dtype)
        if action_dim is not None and actions.shape[1] != action_dim:
            raise UserError(f"path {i}: actions have {actions.shape[1]} dimensions, the task has {action_dim}",
                            "import the file under the task it was recorded on (--task)")
        row = {"images": images, "actions": actions.astype(np.float32),
               "rewards": _as_array(i, "rewards", p["rewards"]).reshape(-1).astype(np.float32),
               "observations": per_step("observations", p["observations"], np.float32)}
        infos = p.get("env_infos") or {}
        if not isinstance(infos, dict):
            raise UserError(f"path {i}: env_infos is a {type(infos).__name__}, not a dict",
                            "the file is not in CortexBench's format")
        for src, dst, dtype in (("internal_state", "internal_state", np.float64), ("proprio", "proprio", np.float32),
                                ("gripper_proprio", "proprio", np.float32)):
            if src in infos:
                row[dst] = per_step(src, infos[src], dtype)
        for k, v in row.items():
            if not k.startswith("init_") and v.shape[0] != t:
                raise UserError(f"path {i}: {k!r} has {v.shape[0]} steps, actions have {t}",
                                "the file is not in CortexBench's format")
        init = p.get("init_state_dict")
        if isinstance(init, dict):
            row.update({f"init_{k}": _as_array(i, f"init_state_dict[{k}]", v) for k, v in init.items()})
        if i and set(row) != set(cols):
            raise UserError(f"path {i} has fields {sorted(row)}, path 0 has {sorted(cols)}",
                            "all paths of a file must carry the same fields")
        for k, v in row.items():
            cols.setdefault(k, []).append(v)
        lengths.append(t)
    try:
        out = {k: (np.stack(v) if k.startswith("init_") else np.concatenate(v)) for k, v in cols.items()}
    except ValueError as e:
        raise UserError(f"paths do not share array shapes: {e}", "all paths must have the same image size") from e
    out["lengths"] = np.asarray(lengths, dtype=np.int64)
    return out


def import_pickle(file: str | Path, task: str, check_env: bool = True) -> ImportedDemos:
    """Read an official CortexBench pickle for ``task`` and store it under data/demos/imported/."""
    from bench.registry import TASKS
    from bench.provenance import package_versions

    spec = TASKS.get(task)
    file = Path(file)
    if not file.is_file():
        raise UserError(f"no file at {str(file)!r}", "give the path of a CortexBench .pickle")
    raw = file.read_bytes()
    try:
        paths = safe_load(raw)
    except UserError as e:  # the loader knows bytes, not paths: name the file
        raise UserError(f"{str(file)!r}: {e.problem}", e.fix) from e
    action_dim = None
    if check_env:
        with spec.make_env() as env:
            action_dim = env.action_dim
    arrays = convert_paths(paths, action_dim)
    meta = {
        "task": task, "suite": spec.suite, "format": FORMAT_VERSION, "source": str(file),
        "source_sha256": hashlib.sha256(raw).hexdigest(), "episodes": int(len(arrays["lengths"])),
        "image_shape": list(arrays["images"].shape[1:]), "fields": sorted(arrays),
        "returns": [float(r.sum()) for r in np.split(arrays["rewards"], np.cumsum(arrays["lengths"])[:-1])],
        "checksum": arrays_checksum(arrays), "versions": package_versions(),
    }
    path = imported_path(task)
    save_npz(path, arrays)
    write_json(path.with_suffix(".json"), meta)
    return ImportedDemos(task, arrays, meta)


def imported_episodes(task: str) -> int:
    """How many episodes the imported file holds, read from its archive index and ``lengths`` alone (a
    run's pre-check: the images are not read)."""
    path = imported_path(task)
    try:
        with np.load(path, allow_pickle=False) as z:
            return len(z["lengths"])
    except Exception as e:  # noqa: BLE001 - BadZipFile, EOFError, KeyError, ValueError, OSError
        raise UserError(f"cannot read imported demonstrations {str(path)!r}: {type(e).__name__}: {e}",
                        f"import them again with `bench demos import FILE --task {task}`") from e


def load_imported(task: str) -> ImportedDemos:
    path = imported_path(task)
    if not path.exists():
        raise UserError(f"no imported demonstrations for {task!r} at {str(path)!r}",
                        f"import them with `bench demos import FILE --task {task}`")
    meta_path = path.with_suffix(".json")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    except Exception as e:  # noqa: BLE001 - BadZipFile, EOFError, ValueError, OSError, JSONDecodeError
        raise UserError(f"cannot read imported demonstrations {str(path)!r}: {type(e).__name__}: {e}",
                        f"import them again with `bench demos import FILE --task {task}`") from e
    if meta.get("checksum") and arrays_checksum(arrays) != meta["checksum"]:
        raise UserError(f"imported demonstrations {str(path)!r} do not match their checksum",
                        f"import them again with `bench demos import FILE --task {task}`")
    return ImportedDemos(task, arrays, meta)
