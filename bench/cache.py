"""A disk cache for everything frozen: rendered frames, encoder inputs and features.

Values are keyed by a hash of everything they depend on (the caller builds the key dict), stored as
``.npy`` (frames, uint8) or ``.pt`` (tensors), written atomically.  ``ORCA_CACHE`` moves the cache;
deleting it is always safe.  Computing an entry holds an advisory lock on it, so sweep workers that
need the same frames or features at once compute them once: the others wait, then read.  An entry that
cannot be read, or that reads as something other than what its caller expects (``shape`` / ``dtype``: a
file overwritten by hand, a half-copied cache), is moved aside (``<entry>.corrupt-<time>``, kept for
inspection), reported in one line naming it, and recomputed; temporaries a killed writer left are removed.
"""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from bench.io import atomic_path, first_line, set_aside, stable_hash, write_text
from bench.provenance import REPO_ROOT


def cache_root() -> Path:
    return Path(os.environ.get("ORCA_CACHE", REPO_ROOT / ".cache" / "orca-bench"))


class DiskCache:
    def __init__(self, kind: str, root: Path | None = None):
        self.dir = (root or cache_root()) / kind
        self.hits = 0
        self.misses = 0
        #: Entries found unreadable, set aside and recomputed by this instance.
        self.healed: list[str] = []

    def path(self, key: dict[str, Any], suffix: str) -> Path:
        return self.dir / f"{stable_hash(key, 24)}{suffix}"

    def get_or_compute_array(self, key: dict[str, Any], compute: Callable[[], np.ndarray],
                             shape: tuple | None = None, dtype=None) -> np.ndarray:
        """The cached array for ``key`` (computed and stored when missing).  ``shape`` (``None`` for any
        size of a dimension, ``...`` for any trailing dimensions) and ``dtype`` are what it must be."""
        def save(value, tmp):
            with open(tmp, "wb") as f:
                np.save(f, value, allow_pickle=False)

        return self._get_or_compute(key, ".npy", lambda p: np.load(p, allow_pickle=False),
                                    lambda: np.ascontiguousarray(compute()), save,
                                    lambda v: mismatch(v, np.ndarray, shape, dtype))

    def get_or_compute_tensor(self, key: dict[str, Any], compute: Callable[[], torch.Tensor],
                              shape: tuple | None = None, dtype=None) -> torch.Tensor:
        """As ``get_or_compute_array``, for a torch tensor."""
        return self._get_or_compute(key, ".pt", lambda p: torch.load(p, map_location="cpu", weights_only=True),
                                    lambda: compute().detach().cpu().contiguous(), lambda v, tmp: torch.save(v, tmp),
                                    lambda v: mismatch(v, torch.Tensor, shape, dtype))

    def _get_or_compute(self, key, suffix, load, compute, save, check):
        path = self.path(key, suffix)
        value = self._read(path, load, check, heal=False)
        if value is not None:
            return value
        with _locked(path):
            # Another process may have computed it while this one waited; a file that still cannot be
            # read (truncated by a full disk, a copy, a crash outside atomic writes) is set aside.
            value = self._read(path, load, check, heal=True)
            if value is not None:
                return value
            for stale in path.parent.glob(f".{path.name}.*.tmp{path.suffix}"):  # a killed writer's (we hold the lock)
                stale.unlink(missing_ok=True)
            self.misses += 1
            value = compute()
            with atomic_path(path) as tmp:
                save(value, tmp)
            self._write_key(path, key)
        return value

    def _read(self, path: Path, load, check, heal: bool):
        """The value at ``path``, or None when there is none (or, outside the lock, it cannot be read or
        is not what ``check`` expects: the caller retries under the lock, where such an entry is moved
        aside and recomputed)."""
        if not path.exists():
            return None
        try:
            value = load(path)
        except MemoryError:  # the machine's problem, not the entry's
            raise
        except Exception as e:  # noqa: BLE001 - any failure to read a cache entry means: compute it again
            problem = f"is an unreadable cache entry ({type(e).__name__}: {first_line(e, 200)})"
        else:
            wrong = check(value)
            if wrong is None:
                self.hits += 1
                return value
            problem = f"is a cache entry that {wrong}"
        if heal and path.exists():
            set_aside(path, "corrupt", f"{problem}; recomputing it")
            self.healed.append(str(path))
        return None

    def _write_key(self, path: Path, key: dict[str, Any]) -> None:
        # The key beside the value: makes the cache inspectable (`cat .cache/orca-bench/*/x.json`).
        write_text(path.with_suffix(".json"), json.dumps(key, sort_keys=True, default=str, indent=1))


def mismatch(value, kind: type, shape: tuple | None, dtype) -> str | None:
    """How ``value`` differs from a ``kind`` of ``shape`` and ``dtype`` (None: it does not)."""
    if not isinstance(value, kind):
        return f"holds a {type(value).__name__}, not a {kind.__name__}"
    got = tuple(value.shape)
    if shape is not None:
        open_end = bool(shape) and shape[-1] is Ellipsis
        fixed = shape[:-1] if open_end else shape
        ok = len(got) >= len(fixed) if open_end else len(got) == len(fixed)
        if not ok or any(want is not None and want != g for want, g in zip(fixed, got)):
            said = ", ".join("any" if w is None else "..." if w is Ellipsis else str(w) for w in shape)
            return f"has shape {got}, where ({said}) is expected"
    if dtype is not None and value.dtype != dtype:
        name = lambda d: getattr(d, "__name__", str(d))  # noqa: E731 - numpy's scalar types print as classes
        return f"has dtype {name(value.dtype)}, where {name(dtype)} is expected"
    return None


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive advisory lock beside ``path`` (released by the kernel if the holder dies)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no cross-process de-duplication, still correct
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
