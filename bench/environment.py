"""The ORCA_* environment variables a command reads, checked once when it starts (bad values would
otherwise fail a run after its work, or quietly write into the current folder)."""
from __future__ import annotations

import os
from pathlib import Path

from bench.errors import UserError
from bench.progress import interval_seconds

#: Variables naming a folder -> what lives there (each module that reads one has its default).
FOLDERS = {
    "ORCA_CACHE": "the cache of frames, features and checkpoints",
    "ORCA_DEMOS_DIR": "the demonstrations",
    "ORCA_LIBERO_HOME": "LIBERO's assets and config",
}


def check_environment(environ=os.environ) -> None:
    for var, what in FOLDERS.items():
        value = environ.get(var)
        if value is None:
            continue
        if not value.strip():
            raise UserError(f"{var} is set but empty", f"unset it, or set it to the folder for {what}")
        try:
            why = _not_a_folder(Path(value))
        except OSError as e:  # e.g. a parent that cannot be searched
            why = f"cannot be looked at ({e.strerror or e})"
        if why:
            raise UserError(f"{var}={value!r} {why}", f"set it to a folder for {what} (one that exists or can be made)")
    interval_seconds(environ)


def _not_a_folder(path: Path) -> str:
    """"" when ``path`` is a folder or can be made as one (the nearest existing ancestor is probed with a
    temporary sub-folder, removed again); else why not."""
    import tempfile

    from bench.io import blocking_file

    blocker = blocking_file(path.absolute())
    if blocker is not None:
        if blocker == path.absolute():
            return "is a file, not a folder"
        return f"cannot be created: {str(blocker)!r} is a file"
    if path.is_dir():
        return ""
    base = next(p for p in path.absolute().parents if p.exists())
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".orca-probe.", dir=base))
    except OSError as e:
        return f"cannot be created: no folder can be made in {str(base)!r} ({e.strerror or e})"
    return ""
