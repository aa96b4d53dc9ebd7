"""Progress of long stages: a tqdm bar on a terminal, a few plain lines in a log, nothing when quiet.

A bar redraws itself with carriage returns, which a SLURM, CI or ``> log`` file keeps as hundreds of
lines; off a terminal a stage prints one line each time it passes another 10% (and at least
``ORCA_PROGRESS_SECONDS``, default 30 s, after its last line) and one line when it ends:
``train hammer/scr/seed0: 10/10 epoch, 2.1 s``.  ``bench --quiet`` (or ``ORCA_QUIET=1``) prints no
progress at all: commands print only their per-run summary lines.

The mode is read from the environment on every call, so spawned workers (sweeps, evaluation pools,
demo generation) follow the process that started them.  Lines and bars go to stderr: stdout stays for
results (``bench eval`` prints JSON there).
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
from typing import Iterable, Iterator, TypeVar

QUIET_ENV = "ORCA_QUIET"
SECONDS_ENV = "ORCA_PROGRESS_SECONDS"

T = TypeVar("T")


def interval_seconds(environ=os.environ) -> float:
    """``ORCA_PROGRESS_SECONDS`` (default 30; 0: a line at every update), or a UserError naming it."""
    import math

    from bench.errors import UserError

    text = environ.get(SECONDS_ENV, "30")
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise UserError(f"{SECONDS_ENV}={text!r} is not a number of seconds",
                        "set it to 0 or more (default 30: the most seconds between progress lines in a log)")
    return value


def quiet() -> bool:
    return os.environ.get(QUIET_ENV, "") not in ("", "0")


def set_quiet(on: bool = True) -> None:
    """Quiet for this process and every process it starts (they inherit the environment)."""
    os.environ[QUIET_ENV] = "1" if on else "0"


@contextlib.contextmanager
def quiet_while(on: bool = True):
    """Quiet inside the block when ``on`` (the env var its workers inherit), as before after it."""
    before = os.environ.get(QUIET_ENV)
    if on:
        set_quiet()
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(QUIET_ENV, None)
        else:
            os.environ[QUIET_ENV] = before


def mode() -> str:
    """"quiet", "bar" (stderr is a terminal) or "lines"."""
    if quiet():
        return "quiet"
    isatty = getattr(sys.stderr, "isatty", None)
    return "bar" if isatty is not None and isatty() else "lines"


class Progress:
    """A counter with tqdm's small interface (``update``, ``set_postfix``, ``close``) in every mode."""

    def __init__(self, desc: str, total: int | None = None, unit: str = "it", initial: int = 0,
                 position: int | None = None, leave: bool = False, disable: bool = False):
        self.desc, self.total, self.unit, self.n = desc, total, unit, initial
        self.mode = "quiet" if disable else mode()
        self._bar = None
        self._postfix = ""
        self._t0 = self._last = time.monotonic()
        self._interval = interval_seconds()
        self._next_step = self._step_of(initial) + 1
        self._closed = False
        if self.mode == "bar":
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, position=position, leave=leave,
                             dynamic_ncols=True)

    def _step_of(self, n: int) -> int:  # completed tenths
        return int(10 * n / self.total) if self.total else 0

    def _line(self, final: bool) -> None:
        count = f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"
        elapsed = time.monotonic() - self._t0
        tail = f", {self._postfix}" if self._postfix else ""
        print(f"{self.desc.strip()}: {count} {self.unit}, {elapsed:.1f} s{tail}" + ("" if final else " ..."),
              file=sys.stderr, flush=True)

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._bar is not None:
            self._bar.update(n)
        elif self.mode == "lines":
            now = time.monotonic()
            passed = self._step_of(self.n) >= self._next_step if self.total else True
            if passed and now - self._last >= self._interval and (self.total is None or self.n < self.total):
                self._line(final=False)
                self._last = now
                self._next_step = self._step_of(self.n) + 1

    def set_postfix(self, **values) -> None:
        if self._bar is not None:
            self._bar.set_postfix(**values)
        self._postfix = ", ".join(f"{k} {v}" for k, v in values.items())

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        elif self.mode == "lines":
            self._line(final=True)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def track(iterable: Iterable[T], desc: str, total: int | None = None, unit: str = "it",
          initial: int = 0) -> Iterator[T]:
    """``iterable`` with progress; with an empty ``desc`` (the callers' "no progress") it is returned as is."""
    if not desc or quiet():
        return iter(iterable)
    if total is None and hasattr(iterable, "__len__"):
        total = initial + len(iterable)  # type: ignore[arg-type]
    return _tracked(iterable, Progress(desc, total, unit, initial))


def _tracked(iterable: Iterable[T], bar: Progress) -> Iterator[T]:
    with bar:
        for item in iterable:
            yield item
            bar.update(1)
