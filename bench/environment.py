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
        path = Path(value)
        if path.exists() and not path.is_dir():
            raise UserError(f"{var}={value!r} is a file, not a folder", f"set it to the folder for {what}")
        if not path.exists():  # it will be made: under a file, or where no folder can be made, fails now
            why = _cannot_create(path)
            if why:
                raise UserError(f"{var}={value!r} cannot be created: {why}", f"set it to a folder for {what} "
                                "that exists or can be made")
    interval_seconds(environ)


def _cannot_create(path: Path) -> str:
    """Why ``path`` (missing) could not be made as a folder, or "": its nearest existing ancestor must be a
    folder a sub-folder can be made in (probed with a temporary one, removed again)."""
    import tempfile

    base = next((p for p in path.absolute().parents if p.exists()), None)
    if base is None or not base.is_dir():
        return f"{str(base)!r} is a file"
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".orca-probe.", dir=base))
    except OSError as e:
        return f"no folder can be made in {str(base)!r} ({e.strerror or e})"
    return ""
