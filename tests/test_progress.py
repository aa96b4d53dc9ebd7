"""What a command prints: a bar on a terminal, a few plain lines in a log file, only the per-run summary
lines with --quiet, and none of the pinned libraries' known harmless notices (while new ones still show)."""
import io
import subprocess
import sys
import textwrap

import pytest

from bench import progress

LOSS_TYPE_NOTICE = "loss_type=None"
ADROIT_NOTICE = "reward functions were updated"
# A tiny SD run on an Adroit task: it meets both notices (the traced SD stages hold the CLIP text model).
CHEAP = ["--task", "pen", "--method", "scr", "--seeds", "0", "--set", "profile.epochs=1", "--set", "profile.eval_every=1",
         "--set", 'profile.demos={"adroit": 1}', "--set", 'profile.eval_episodes={"adroit": 1}']


class _Terminal(io.StringIO):
    def isatty(self):
        return True


class _Stderr:
    """pytest's captured stderr (not a terminal), read like a buffer."""

    def __init__(self, capsys):
        self._capsys, self._text = capsys, ""

    def getvalue(self) -> str:
        self._text += self._capsys.readouterr().err
        return self._text


@pytest.fixture
def stderr(monkeypatch, capsys):
    monkeypatch.delenv(progress.QUIET_ENV, raising=False)
    return _Stderr(capsys)


def test_off_a_terminal_a_stage_prints_at_most_a_line_per_tenth_and_one_at_its_end(stderr, monkeypatch):
    monkeypatch.setenv(progress.SECONDS_ENV, "0")  # no time floor: only the 10% steps limit the lines
    assert list(progress.track(range(1000), "train x", unit="epoch")) == list(range(1000))
    lines = stderr.getvalue().splitlines()
    assert "\r" not in stderr.getvalue()
    assert len(lines) == 10, lines  # 10%, ..., 90%, then the end line
    assert lines[0].startswith("train x: 100/1000 epoch, ") and lines[0].endswith(" ...")
    assert lines[-1].startswith("train x: 1000/1000 epoch, ") and lines[-1].endswith(" s")


def test_the_time_floor_keeps_a_fast_stage_to_its_end_line(stderr, monkeypatch):
    monkeypatch.setenv(progress.SECONDS_ENV, "3600")
    list(progress.track(range(5000), "eval y", unit="step"))
    lines = stderr.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("eval y: 5000/5000 step, "), lines


def test_a_resumed_stage_counts_from_where_it_started(stderr):
    list(progress.track(range(8, 11), "train z", unit="epoch", initial=7, total=10))
    assert stderr.getvalue().startswith("train z: 10/10 epoch")


def test_a_counter_off_a_terminal_shows_its_postfix(stderr, monkeypatch):  # bench demos' per-task counter
    monkeypatch.setenv(progress.SECONDS_ENV, "0")
    with progress.Progress("pen                   ", total=4, unit="demo", initial=1) as bar:
        for seed in (5, 6, 7):
            bar.set_postfix(seed=seed, quality="0.9")
            bar.update(1)
    lines = stderr.getvalue().splitlines()
    assert lines == [l for l in lines if l.startswith("pen: ")] and len(lines) == 3, lines
    assert lines[0].startswith("pen: 2/4 demo, ") and lines[0].endswith(", seed 5, quality 0.9 ...")
    assert lines[-1].startswith("pen: 4/4 demo, ") and lines[-1].endswith(", seed 7, quality 0.9")


def test_on_a_terminal_it_is_a_tqdm_bar(monkeypatch):
    monkeypatch.delenv(progress.QUIET_ENV, raising=False)
    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)  # in the test body: pytest's capture set sys.stderr before it
    assert progress.mode() == "bar"
    list(progress.track(range(50), "frames t", unit="demo"))
    assert "\r" in term.getvalue() and "frames t" in term.getvalue()


def test_quiet_and_no_label_print_nothing(stderr, monkeypatch):
    list(progress.track(range(10), ""))  # callers pass "" when asked for no progress
    monkeypatch.setenv(progress.QUIET_ENV, "1")
    list(progress.track(range(10), "train q"))
    with progress.Progress("demos", total=3) as bar:
        bar.update(3)
    assert stderr.getvalue() == ""


def test_global_and_per_command_quiet_reach_worker_processes(monkeypatch):
    from bench.cli import build_parser

    monkeypatch.setenv(progress.QUIET_ENV, "0")  # restored after the test: main() sets it
    for argv in (["--quiet", "list", "tasks"], ["list", "tasks", "--quiet"]):
        args = build_parser().parse_args(argv)
        assert args.global_quiet or args.quiet
    import bench.commands.list as list_command

    seen = []

    def child(args):  # what a worker the command starts would see
        seen.append(subprocess.run([sys.executable, "-c", "from bench.progress import quiet; print(quiet())"],
                                   capture_output=True, text=True).stdout.strip())

    monkeypatch.setattr(list_command, "run", child)
    from bench.cli import main

    assert main(["--quiet", "list", "profiles"]) == 0 and main(["list", "profiles"]) == 0
    assert seen == ["True", "False"] and not progress.quiet()  # and this process is as it was


def bench(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.slow
def test_a_run_logged_to_a_file_is_a_few_lines_and_quiet_is_its_summary_line(tmp_path):
    log = tmp_path / "log"
    with open(log, "w") as f:  # `bench run ... > log 2>&1`
        rc = subprocess.run([sys.executable, "-m", "bench.cli", "run", *CHEAP, "--results-dir", str(tmp_path / "a")],
                            stdout=f, stderr=subprocess.STDOUT).returncode
    text = log.read_text()
    assert rc == 0, text
    assert "\r" not in text
    lines = text.splitlines()
    # A line per stage (frames, features x2, eval, train) + the summary; a stage slower than 30 s may add
    # one per 10% (a bar wrote 15 redrawn lines for this run, hundreds for a suite).
    assert 1 < len(lines) <= 10, lines
    assert lines[-1].startswith("pen ") and "best" in lines[-1]
    assert LOSS_TYPE_NOTICE not in text and ADROIT_NOTICE not in text

    quiet = bench("--quiet", "run", *CHEAP, "--results-dir", str(tmp_path / "b"))
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stderr == ""  # no progress, and neither library notice
    assert len(quiet.stdout.splitlines()) == 1 and quiet.stdout.startswith("pen ")


@pytest.mark.slow
def test_a_sweep_log_is_its_per_run_lines_and_workers_add_no_noise(tmp_path):
    out = bench("--quiet", "sweep", "table1", "--tasks", "reacher-easy", "--methods", "scr", "--seeds", "0", "--jobs", "1",
                "--results-dir", str(tmp_path), "--set", "profile.epochs=1", "--set", "profile.eval_every=1",
                "--set", 'profile.demos={"dmc": 1}', "--set", 'profile.eval_horizon={"dmc": 50}')
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stderr == "", out.stderr  # the worker process met the SD text model: no loss_type notice
    assert "\r" not in out.stdout
    assert any(l.startswith("[1/1] done") for l in out.stdout.splitlines()), out.stdout
    assert len(out.stdout.splitlines()) <= 4, out.stdout  # header, the run's line, the summary


# --- known library notices: dropped at their source, and only they ------------------------------------------
def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True)


def test_the_adroit_notice_alone_is_dropped():
    out = _python("""
        import warnings
        from suites.adroit import _make_gym
        _make_gym("AdroitHandPen-v1").close()
        warnings.warn("an unrelated new warning")
    """)
    assert out.returncode == 0, out.stderr
    assert ADROIT_NOTICE not in out.stderr
    assert "an unrelated new warning" in out.stderr  # no blanket filter left behind

    other = _python("""
        from importlib.metadata import version  # the installed version, without importing the package
        from farama_notifications import notifications
        notifications.setdefault("gymnasium_robotics", {})[version("gymnasium_robotics")] = "some other notice"
        from suites.adroit import _import_gymnasium_robotics
        _import_gymnasium_robotics()
    """)
    assert "some other notice" in other.stderr, other.stderr


def test_the_text_encoder_says_it_has_no_loss_and_transformers_still_warns_for_others():
    out = _python("""
        import sys
        from transformers import CLIPTextModel
        from encoders.text import build_text_encoder, tiny_text_config
        def read_every_attribute(module):  # as TorchScript's tracer does for every module it traces
            for m in module.modules():
                for name in dir(m):
                    getattr(m, name, None)

        enc = build_text_encoder(None)
        assert enc.model.loss_function is None
        read_every_attribute(enc)
        sys.stderr.write("MARK\\n"); sys.stderr.flush()
        read_every_attribute(CLIPTextModel(tiny_text_config()))  # a model without the fix: transformers warns
    """)
    assert out.returncode == 0, out.stderr
    before, _, after = out.stderr.partition("MARK\n")
    assert LOSS_TYPE_NOTICE not in before, before
    assert LOSS_TYPE_NOTICE in after, out.stderr
