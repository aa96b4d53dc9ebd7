"""Process utilities shared by sweep workers, evaluation workers and launchers: thread caps, dying with
the parent, core counts.  Their own module (importing nothing of the bench), so the evaluator does not
import the sweep, which imports the runner, which imports the evaluator."""
from __future__ import annotations

import os
import sys


def set_threads(threads: int) -> None:
    """Cap CPU threads so jobs x threads <= cores: env vars for libraries not yet imported, torch if it is."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)
    die_with_parent()


def die_with_parent() -> None:
    """A killed sweep must not leave workers running (and writing records) behind it: on Linux, ask the
    kernel to end this worker when its parent dies."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        except OSError:
            pass


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def threads_per_job(jobs: int, cores: int | None = None) -> int:
    return max(1, (cores or available_cores()) // max(1, jobs))
