"""Atomic file writes and stable hashing: nothing half-written is ever left under its final name."""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it is renamed onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temporary keeps the real extension: writers that pick a format by it (imageio, savefig) see it.
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def warn(message: str) -> None:
    """One line on stderr: something was wrong, the bench dealt with it and goes on."""
    print(f"bench: warning: {message}", file=sys.stderr, flush=True)


#: Loaders' own advice on a file holding pickled objects is to load it unsafely: never passed on to the user.
UNSAFE_ADVICE = ("Weights only load failed", "If you trust the file", "allow_pickle")


def first_line(e: BaseException, width: int = 160) -> str:
    """An exception's first line for a one-line message, marked where it is cut (a loader's advice to unpickle
    the file is replaced by what it means: the file holds pickled objects, which are never loaded)."""
    text = str(e).strip()
    if any(a in text for a in UNSAFE_ADVICE):
        return "it holds pickled objects, which orca-bench never unpickles"
    lines = text.splitlines()
    line = lines[0] if lines else ""
    return line if len(line) <= width else line[:width].rstrip() + "..."


def set_aside(path: str | Path, reason: str, why: str = "") -> Path:
    """Move ``path`` to ``<path>.<reason>-<UTC time>`` (kept for inspection, never read again) and say so in
    one line naming both files; returns the new path."""
    path = Path(path)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target = path.with_name(f"{path.name}.{reason}-{stamp}")
    n = 1
    while target.exists():
        target = path.with_name(f"{path.name}.{reason}-{stamp}-{n}")
        n += 1
    os.replace(path, target)
    warn(f"{path} {why or reason}; moved it to {target.name}")
    return target


def require_path(path: str | Path, what: str, fix: str = "") -> Path:
    """``path`` as given, refusing an empty one: Path("") is the working folder, so an empty flag would
    write there (or read a default) unasked.  ``fix`` says what to give instead (default: a folder path)."""
    from bench.errors import UserError

    if not str(path).strip():
        raise UserError(f"{what} is empty", fix or f"give {what} a folder path")
    return Path(path)


def blocking_file(folder: str | Path) -> Path | None:
    """The first of ``folder`` and its ancestors that exists and is not a folder (so ``folder`` cannot be
    made), else None."""
    folder = Path(folder)
    # A dangling symlink blocks too: it exists as a name, so nothing can be made there.
    return next((p for p in (folder, *folder.parents) if (p.exists() or p.is_symlink()) and not p.is_dir()), None)


def check_writable_dir(path: str | Path, what: str = "folder") -> Path:
    """Write (then delete) a file in ``path``, or in its nearest existing ancestor when it does not exist yet:
    an unwritable results folder is found before a run starts, not after hours of training.  Nothing is
    created, so a later check that refuses the command leaves no empty folder; writers make their folders."""
    from bench.errors import UserError

    path = require_path(path, what)
    blocker = blocking_file(path)
    if blocker is not None:
        kind = "a symlink to nothing" if blocker.is_symlink() and not blocker.exists() else "a file, not a folder"
        raise UserError(f"{what} {str(path)!r} is not writable: {str(blocker)!r} is {kind}",
                        "give a folder path (one that exists or can be created)")
    existing = next(p for p in (path, *path.absolute().parents) if p.exists())
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", dir=existing)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise UserError(f"{what} {str(path)!r} is not writable: {e.strerror or e}",
                        "give a folder you can write to (or fix its permissions)") from e
    return path


def check_writable_file(path: str | Path, what: str = "file", suffix: str = "") -> Path:
    """An output file's folder is writable and the path is not a folder (nor ends in a separator, which
    ``Path`` would drop), with ``suffix`` when given: checked before the work that makes it."""
    from bench.errors import UserError

    raw = os.fspath(path)
    path = Path(path)
    if path.is_dir() or raw.endswith(("/", os.sep)):
        raise UserError(f"{what} {raw!r} is a folder, not a file", "give the path of the file to write")
    if suffix and path.suffix.lower() != suffix:
        raise UserError(f"{what} {raw!r} does not end in {suffix}", f"give a {suffix} path: the file written is one")
    check_writable_dir(path.parent, f"{what}'s folder")
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: str | Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (Path,)):
        return str(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def stable_hash(obj: Any, n: int = 16) -> str:
    """Hash of a JSON-able object, independent of dict order."""
    text = json.dumps(obj, sort_keys=True, default=_json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def save_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes(path, buf.getvalue())


def save_torch(path: str | Path, obj: Any) -> None:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes(path, buf.getvalue())


def load_torch(path: str | Path) -> Any:
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def arrays_checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()
