"""A disk cache for everything frozen: rendered frames, encoder inputs and features.

Values are keyed by a hash of everything they depend on (the caller builds the key dict), stored as
``.npy`` (frames, uint8) or ``.pt`` (tensors), written atomically.  ``ORCA_CACHE`` moves the cache;
deleting it is always safe.  Computing an entry holds an advisory lock on it, so sweep workers that
need the same frames or features at once compute them once: the others wait, then read.  An entry that
cannot be read is moved aside (``<entry>.corrupt-<time>``, kept for inspection), reported in one line
naming it, and recomputed.
"""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from bench.io import atomic_path, set_aside, stable_hash, write_text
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

    def get_or_compute_array(self, key: dict[str, Any], compute: Callable[[], np.ndarray]) -> np.ndarray:
        def save(value, tmp):
            with open(tmp, "wb") as f:
                np.save(f, value, allow_pickle=False)

        return self._get_or_compute(key, ".npy", lambda p: np.load(p, allow_pickle=False),
                                    lambda: np.ascontiguousarray(compute()), save)

    def get_or_compute_tensor(self, key: dict[str, Any], compute: Callable[[], torch.Tensor]) -> torch.Tensor:
        return self._get_or_compute(key, ".pt", lambda p: torch.load(p, map_location="cpu", weights_only=True),
                                    lambda: compute().detach().cpu().contiguous(), lambda v, tmp: torch.save(v, tmp))

    def _get_or_compute(self, key, suffix, load, compute, save):
        path = self.path(key, suffix)
        value = self._read(path, load, heal=False)
        if value is not None:
            return value
        with _locked(path):
            # Another process may have computed it while this one waited; a file that still cannot be
            # read (truncated by a full disk, a copy, a crash outside atomic writes) is set aside.
            value = self._read(path, load, heal=True)
            if value is not None:
                return value
            self.misses += 1
            value = compute()
            with atomic_path(path) as tmp:
                save(value, tmp)
            self._write_key(path, key)
        return value

    def _read(self, path: Path, load, heal: bool):
        """The value at ``path``, or None when there is none (or, outside the lock, it cannot be read:
        the caller retries under the lock, where an unreadable entry is moved aside and recomputed)."""
        if not path.exists():
            return None
        try:
            value = load(path)
        except MemoryError:  # the machine's problem, not the entry's
            raise
        except Exception as e:  # noqa: BLE001 - any failure to read a cache entry means: compute it again
            if heal and path.exists():
                set_aside(path, "corrupt", f"is an unreadable cache entry ({type(e).__name__}: {_first_line(e)}); "
                                           "recomputing it")
                self.healed.append(str(path))
            return None
        self.hits += 1
        return value

    def _write_key(self, path: Path, key: dict[str, Any]) -> None:
        # The key beside the value: makes the cache inspectable (`cat .cache/orca-bench/*/x.json`).
        write_text(path.with_suffix(".json"), json.dumps(key, sort_keys=True, default=str, indent=1))


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return text[0][:200] if text else ""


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
