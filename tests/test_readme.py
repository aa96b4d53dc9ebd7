"""Every command in README.md's ```bash blocks works as written, on a fresh copy of this working tree.

The commands are read from README.md when the tests are collected, so a command added there is tested
the day it is added.  The README writes them as a usage synopsis, which this file expands:

* ``# ...`` is a comment; `` | `` (with spaces) separates whole commands: ``bench weights | bench params``;
* ``[...]`` is optional and is included: ``bench run ... [--task hammer]`` runs with ``--task hammer``;
* ``a|b|c`` (no spaces) is a choice: one command per choice (``--launcher local|slurm|ray``: three);
* an all-capitals word is a placeholder, filled from ``PLACEHOLDERS``.

The copy holds what a clone holds (git's tracked and not-ignored files: committed records, demos, no
checkpoints, no caches) and runs its own code (``PYTHONPATH``), so a command that writes ``results/``
never touches this tree.  A command too expensive for a test is in ``SKIP`` with the reason; it is still
checked to parse (``bench``) or to name a target (``make -n``).
"""
from __future__ import annotations

import functools
import itertools
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

#: Reviewed: what is not run here, and why.
SKIP = {
    "make table1": "the small profile's Table 1: renders the committed records, then runs what they lack (hours on "
                   "2 cores); its two steps, `bench sweep table1` and `bench table table1`, are README commands "
                   "run here",
    "make test": "the test suite itself",
    "bench perf": "times every encoder at tiny and full size: about 5 min on 2 cores",
    "bench pretrain all": "trains every small backbone (about an hour on 2 cores); tests/test_pretraining.py runs "
                          "each recipe for a few steps",
    "bench pretrain siglip-small": "trains siglip-small (about 6 min on 2 cores); tests/test_pretraining.py runs "
                                   "`bench pretrain NAME --steps N --out DIR` end to end on a toy pool",
    "bench probe": "probes 25 representations on 12 tasks (about 20 min on 2 cores); tests/test_pretraining.py "
                   "checks the probe on a known linear map",
}
#: Placeholder -> value ("{tmp}": a fresh empty folder).  DIR is the default, the clone's own results/: its
#: committed records are what a fresh clone's `bench run` finds (training is run by `bench eval --retrain`).
PLACEHOLDERS = {"DIR": "results"}
#: Known harmless library notices (silenced at their source): none may reappear in any command's output.
NOISE = ("loss_type=None", "reward functions were updated")
PROGRAMS = ("bench", "make")
#: Per command; one that trains for longer means the committed records went stale (see `_require_current`).
TIMEOUT_S = 600


def readme_lines(text: str) -> list[str]:
    out = []
    for block in re.findall(r"^```bash\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.splitlines():
            line = re.sub(r"(^|\s)#.*$", "", line).strip()
            if line:
                out.append(line)
    return out


def expand(line: str) -> list[str]:
    """A synopsis line -> the commands it shows (see the module docstring)."""
    commands = []
    for part in line.split(" | "):
        while re.search(r"\[[^\[\]]*\]", part):  # optional groups, innermost first: included
            part = re.sub(r"\[([^\[\]]*)\]", r"\1", part)
        tokens = part.split()
        choices = [t.split("|") for t in tokens]
        n = max(len(c) for c in choices)
        for i in range(n):  # every choice once (zipped, not a cross product)
            commands.append(" ".join(c[i % len(c)] for c in choices))
    return commands


def readme_commands() -> list[str]:
    return list(dict.fromkeys(itertools.chain.from_iterable(expand(l) for l in readme_lines(README.read_text()))))


def test_the_synopsis_expands_as_documented():
    assert expand("bench list [tasks|methods]") == ["bench list tasks", "bench list methods"]
    assert expand("bench a | bench b --x 1") == ["bench a", "bench b --x 1"]
    assert expand("bench run --seeds 0,1 [--task hammer] [--results-dir DIR]") == [
        "bench run --seeds 0,1 --task hammer --results-dir DIR"]
    assert expand("bench t --f md|tex --c p|q|r") == ["bench t --f md --c p", "bench t --f tex --c q",
                                                      "bench t --f md --c r"]
    assert readme_lines("x\n```bash\nmake a   # why\n\n# only a comment\n```\n```text\nbench no\n```\n") == ["make a"]
    assert len(readme_commands()) >= 10


@pytest.fixture(scope="module")
def fresh_clone(tmp_path_factory) -> Path:
    """This tree as a clone would have it: git's tracked and untracked-but-not-ignored files."""
    dest = tmp_path_factory.mktemp("clone")
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():  # a tracked file deleted in the tree is not in a clone of it either
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)  # a copy, not a link: commands write into it
    return dest


def _env(clone: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(clone), PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    env.pop("ORCA_QUIET", None)
    # LIBERO's assets are assembled by `make setup` into the ignored .cache/libero of the tree it ran in; the
    # copy carries no ignored files, so it reads this tree's (as a fresh clone reads its own after setup).
    env.setdefault("ORCA_LIBERO_HOME", str(ROOT / ".cache" / "libero"))
    return env


@functools.lru_cache(maxsize=None)
def _stale_table1_runs(clone: str) -> str:
    out = subprocess.run(["bench", "sweep", "table1", "--dry-run"], cwd=clone, env=_env(Path(clone)),
                         capture_output=True, text=True, timeout=TIMEOUT_S)
    assert out.returncode == 0, out.stderr
    return "\n".join(l for l in out.stdout.splitlines() if l.startswith("would run"))


def _require_current(clone: Path) -> None:
    """Commands that train on what the records lack: fine on a clone only while its records are current."""
    stale = _stale_table1_runs(str(clone))
    assert not stale, ("the committed tiny records are stale, so a fresh clone's `make table1` and the README's "
                       "`bench run`/`bench sweep` would rerun them; rerun `make table1` and commit the records:\n"
                       + stale[:2000])


@pytest.mark.slow
@pytest.mark.parametrize("command", readme_commands(), ids=str)
def test_readme_command_works_as_written(command, fresh_clone, tmp_path):
    argv = shlex.split(command)
    if argv[0] not in PROGRAMS:
        pytest.fail(f"README command {command!r} starts with {argv[0]!r}: this test runs {PROGRAMS} commands "
                    "(write other text outside ```bash blocks, or teach test_readme.py)")
    for word in argv:
        if re.fullmatch(r"[A-Z][A-Z_]+", word) and word not in PLACEHOLDERS:
            pytest.fail(f"README command {command!r}: add a value for the placeholder {word} to PLACEHOLDERS")
    argv = [PLACEHOLDERS[w].format(tmp=tmp_path) if w in PLACEHOLDERS else w for w in argv]
    skip = next((reason for prefix, reason in SKIP.items() if command == prefix or command.startswith(prefix + " ")), None)
    if skip:
        _check_parses(argv, fresh_clone)
        pytest.skip(f"not run: {skip} (checked to parse)")
    if argv[:2] in (["bench", "run"], ["bench", "sweep"]) and "--dry-run" not in argv:
        _require_current(fresh_clone)
    out = subprocess.run(argv, cwd=fresh_clone, env=_env(fresh_clone), capture_output=True, text=True,
                         timeout=TIMEOUT_S)
    said = out.stdout + out.stderr
    assert out.returncode == 0, f"`{command}` exited {out.returncode}:\n{said[-3000:]}"
    assert "Traceback" not in said, said[-3000:]
    for notice in NOISE:
        assert notice not in said, f"`{command}` printed the silenced notice {notice!r}"
    if "--retrain" in argv:  # a committed record, recreated: its evaluations must come out again, on its CPU
        assert ("reproduces the record exactly" in out.stderr
                or "fp32 kernels round differently between CPU models" in out.stderr), out.stderr[-2000:]


def _check_parses(argv: list[str], clone: Path) -> None:
    if argv[0] == "make":
        out = subprocess.run(["make", "-n", *argv[1:]], cwd=clone, env=_env(clone), capture_output=True, text=True)
        assert out.returncode == 0, f"`make {' '.join(argv[1:])}`: no such target?\n{out.stderr}"
    else:
        from bench.cli import build_parser

        build_parser().parse_args(argv[1:])  # UserError for a command or flag that does not exist
