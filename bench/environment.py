"""The ORCA_* environment variables a command reads, checked once when it starts (bad values would
otherwise fail a run after its work, or quietly write into the current folder)."""
from __future__ import annotations

import math
import os
from pathlib import Path

from bench.errors import UserError

#: Variables naming a folder -> what lives there (each has a default under the repository).
FOLDERS = {
    "ORCA_CACHE": "the cache of frames, features and checkpoints (default .cache/orca-bench)",
    "ORCA_DEMOS_DIR": "the demonstrations (default data/demos)",
    "ORCA_LIBERO_HOME": "LIBERO's assets and config (default .cache/libero)",
}
from bench.progress import SECONDS_ENV as PROGRESS_SECONDS  # noqa: E402 - one home for the name


def check_environment(environ=os.environ) -> None:
    for var, what in FOLDERS.items():
        value = environ.get(var)
        if value is None:
            continue
        if not value.strip():
            raise UserError(f"{var} is set but empty", f"unset it, or set it to the folder for {what}")
        if Path(value).exists() and not Path(value).is_dir():
            raise UserError(f"{var}={value!r} is a file, not a folder", f"set it to the folder for {what}")
    seconds = environ.get(PROGRESS_SECONDS)
    if seconds is not None:
        try:
            ok = math.isfinite(float(seconds)) and float(seconds) > 0
        except ValueError:
            ok = False
        if not ok:
            raise UserError(f"{PROGRESS_SECONDS}={seconds!r} is not a number of seconds",
                            "set it to a positive number (default 30: the gap between progress lines in a log)")
