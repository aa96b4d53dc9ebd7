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
        if Path(value).exists() and not Path(value).is_dir():
            raise UserError(f"{var}={value!r} is a file, not a folder", f"set it to the folder for {what}")
    interval_seconds(environ)
