"""The real `bench` entry point: bad input gives one line naming the problem and the fix, exit code 2."""
import json
import subprocess
import sys

import pytest


def bench(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.parametrize("args,expect", [
    (["run", "--task", "drawer-opn", "--method", "state-oracle"], "did you mean 'drawer-open'"),
    (["run", "--suite", "metaworl", "--method", "scr"], "unknown suite"),
    (["run", "--task", "hammer", "--method", "scrr"], "did you mean 'scr'"),
    (["run", "--task", "hammer", "--method", "scr", "--seeds", "x"], "bad --seeds"),
    (["run", "--task", "hammer", "--method", "scr", "--set", "profile.epoch=3"], "did you mean epochs"),
    (["run", "--task", "hammer", "--method", "scr", "--config", "/nonexistent.yaml"], "not found"),
    (["run", "--task", "hammer"], "no method given"),
    (["run", "--task", "hammer", "--method", "scr", "--profile", "huge"], "unknown profile"),
    (["list", "thing"], "unknown list kind"),
    (["expert", "train", "--task", "walker-stand"], "give the task SAC settings first"),
    (["expert", "train", "--task", "hammer"], "have no RL expert"),
    (["expert", "list", "--task", "hamer"], "unknown task 'hamer'"),
    (["nonsense"], "invalid choice"),
    (["run", "--bogus"], "unrecognized arguments: --bogus\n  fix: see `bench run --help`"),
    (["probe", "--rows", "siglp"], "unknown --rows 'siglp'"),
    # found by a second bad-input audit: each was ignored, a traceback, or a misleading fix
    (["probe", "--task", "libero-long-multitask"], "the pretraining corpus has no frames of task"),
    (["probe", "--out", ""], "--out is empty"),
    (["probe", "--profile", "paper"], "the probe reads the small backbones pretrained here: use --profile small"),
    (["probe", "--rows", "siglip", "--weights", "siglip=weights/siglip-small"], "--weights without --out"),
    (["probe", "--rows", "siglip", "--weights", "siglip", "--out", "/tmp/p"], "bad --weights 'siglip'"),
    (["probe", "--rows", "siglip", "--weights", "clip=weights/clip-small", "--out", "/tmp/p"],
     "no probed row reads encoder 'clip'"),
    (["probe", "--rows", "siglip", "--weights", "siglip=/nonexistent/siglip-small", "--out", "/tmp/p"],
     "check the path given to --weights siglip="),
    # a sweep nothing of which can start gives the run's own fix, not a generic one
    (["sweep", "table1", "--tasks", "hammer", "--methods", "scr", "--seeds", "0", "--dry-run", "--set",
      "profile.epoch=1"], "(1 run): unknown setting 'profile.epoch'\n  fix: did you mean epochs"),
    (["report", "--out", ""], "--out is empty"),  # each of these four was taken as its default
    (["eval", "--run", "", "--episodes", "1"], "--run is empty"),
    (["eval", "--run", "results/runs/x.json", "--results-dir", ""], "--results-dir is empty"),
    (["perf", "--encoders", ""], "--encoders '' names no encoder"),
    (["run", "--task", "hammer", "--method", "scr", "--set", "profile.eval_every=0"],
     "give 1 or more (epochs between evaluations)"),
    (["run", "--task", "hammer", "--method", "scr", "--device", "cpu", "--set", "profile.device=cuda"],
     "--device cpu and profile.device=cuda (--set / --config) disagree"),
    (["run", "--task", "hammer", "--method", "scr", "--demos", "generated", "--set", "profile.demo_source=imported"],
     "--demos generated and profile.demo_source=imported"),
    (["demos", "--task", "hammer", "--episodes", "2"], "--episodes applies to --verify"),  # was: generation ran
    (["demos", "--verify", "--force"], "--force does not apply to --verify"),
    (["demos", "--verify", "--count", "3"], "--count does not apply to --verify"),
    (["run", "--task", "hammer", "--task", "hammer", "--method", "scr"], "--task names 'hammer' twice"),
    (["run", "--task", "hammer,hammer", "--method", "scr"], "--task names 'hammer' twice"),
    (["attention", "--run", "results/runs/tiny/metaworld/hammer/scr/seed0.json", "--profile", "tinny"],
     "--profile with --run"),  # was: ignored, misspelled or not
    (["demos", "--task", ""], "--task '' names no task"),  # was: every task's demos, hours of planning
    (["demos", "--task", ","], "--task ',' names no task"),
    # one reading of name lists everywhere: a stray comma or a repeated name was dropped silently
    (["sweep", "table1", "--tasks", "walker-stand,", "--dry-run"], "--tasks 'walker-stand,' has an empty task name"),
    (["sweep", "table1", "--methods", "scr,,orca", "--dry-run"], "--methods 'scr,,orca' has an empty method name"),
    (["sweep", "table1", "--methods", "scr,scr", "--dry-run"], "--methods names 'scr' twice"),
    (["demos", "--task", "hammer", "--task", "hammer"], "--task names 'hammer' twice"),
    (["demos", "import", "x.pickle", "--task", "hammer,"], "--task 'hammer,' has an empty task name"),
    (["expert", "list", "--task", "walker-stand,"], "--task 'walker-stand,' has an empty task name"),
    (["probe", "--rows", "sd,,clip"], "--rows 'sd,,clip' has an empty row name"),
    (["probe", "--task", "hammer,hammer"], "--task names 'hammer' twice"),
    (["perf", "--sizes", "tiny,tiny"], "--sizes names 'tiny' twice"),
    (["figure", "fig3a", "--tasks", "hammer,"], "--tasks 'hammer,' has an empty task name"),
    (["attention", "--task", "hammer", "--method", "text-caption", "--words", "hammer,"],
     "--words 'hammer,' has an empty word name"),
    (["attention", "--task", "hammer", "--method", "text-caption", "--resolution", "1000"],
     "--resolution 1000 is over the frames' side (64 px in profile 'tiny')"),  # was: 2 GB of maps
    (["pretrain", "--list", "nosuch"], "--list takes no names"),
    (["pretrain", "--list", "--steps", "5"], "--list takes no --steps"),
    (["pretrain", "clip-small", "--out", ""], "--out is empty"),
    (["expert", "list", "--force"], "--force applies to `bench expert train`"),
    (["figure", "fig9", "--list"], "takes no name"),
    (["perf", "--device", "cudax"], "unknown device 'cudax'"),
    (["sweep", "table1", "--launcher", "slurm", "--jobs", "4", "--dry-run"], "--jobs sets local or Ray"),
    (["sweep", "table1", "--launcher", "slurm", "--submitit-cluster", "bogus", "--dry-run"],
     "unknown submitit cluster 'bogus'"),
    (["sweep", "table1", "--tasks", "hammer", "--methods", "scr", "--seeds", "0", "--force", "--dry-run",
      "--results-dir", "/proc/no-results"], "--results-dir '/proc/no-results' is not writable"),
])
def test_bad_input_is_one_clear_line(args, expect):
    out = bench(*args)
    assert out.returncode == 2, out
    assert expect in out.stderr
    assert "Traceback" not in out.stderr
    assert out.stderr.startswith("bench: error:")


def test_run_takes_tasks_repeated_or_comma_separated_as_demos_and_probe_do():
    from bench.commands.run import resolve_tasks

    assert resolve_tasks(None, ["walker-stand, reacher-easy", "hammer"]) == ["walker-stand", "reacher-easy", "hammer"]
    assert resolve_tasks("dmc", None) == ["cheetah-run", "finger-spin", "reacher-easy", "walker-stand", "walker-walk"]


def test_expert_list_shows_the_asked_for_tasks():
    out = bench("expert", "list", "--task", "walker-stand,hammer")
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == ["walker-stand   no RL expert: its demos come from mppi",
                                       "hammer         no RL expert: its demos come from metaworld-scripted"]


def test_list_shows_every_registry():
    out = bench("list")
    assert out.returncode == 0
    for word in ("tasks:", "drawer-open", "methods:", "state-oracle", "scr", "profiles:", "paper"):
        assert word in out.stdout
    # the multi-task run `bench run --task` takes is listed too, with its tasks
    assert "libero-long-multitask    libero     multi-task run over libero-kitchen-3" in out.stdout


def test_run_writes_a_record(tmp_path):
    out = bench("run", "--task", "button-press-topdown", "--method", "state-oracle", "--seeds", "0",
                "--results-dir", str(tmp_path), "--quiet", "--set", "profile.epochs=2", "--set", "profile.eval_every=2",
                "--set", 'profile.eval_episodes={"metaworld": 1}', "--set", 'profile.demos={"metaworld": 1}')
    assert out.returncode == 0, out.stderr
    paths = list(tmp_path.glob("runs/tiny-*/metaworld/button-press-topdown/state-oracle/seed0.json"))
    assert len(paths) == 1, "runs with overrides live under their own profile label"
    rec = json.loads(paths[0].read_text())
    assert rec["status"] == "ok" and "best" in out.stdout and rec["profile_base"] == "tiny"
    assert rec["profile"] == paths[0].parts[-5] and rec["overrides"]["profile.epochs"] == 2


def test_a_reader_that_leaves_early_gets_no_traceback():
    """`bench list | head -1`: the pipe's reader is gone before the output is written; it stops quietly."""
    import os

    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        p = subprocess.run([sys.executable, "-m", "bench.cli", "list"], stdout=write_end, stderr=subprocess.PIPE,
                           text=True, timeout=120)
    finally:
        os.close(write_end)
    assert p.returncode == 141 and "Traceback" not in p.stderr and "BrokenPipeError" not in p.stderr, p.stderr


@pytest.mark.parametrize("args", [
    ["attention", "--task", "nosuch", "--method", "scr", "--out", "{tmp}/a/x.png"],
    ["eval", "--run", "{tmp}/nope/none.json", "--video", "1"],
    ["report", "--results-dir", "{tmp}/nores", "--out", "{tmp}/r/sub/index.html"],
])
def test_a_refused_command_leaves_no_folder_behind(args, tmp_path):
    """An output folder is checked for writability without being made: a later refusal leaves nothing."""
    out = bench(*[a.format(tmp=tmp_path) for a in args])
    assert out.returncode == 2 and out.stderr.startswith("bench: error:"), out.stderr
    assert list(tmp_path.iterdir()) == [], list(tmp_path.rglob("*"))


def test_table_refuses_a_folder_without_runs(tmp_path):
    out = bench("table", "table1", "--results-dir", str(tmp_path))
    assert out.returncode == 2 and "holds no runs/ folder" in out.stderr, out.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_results_dir_under_a_dangling_symlink_is_refused_before_any_work(tmp_path):
    (tmp_path / "link").symlink_to(tmp_path / "gone")
    out = bench("run", "--task", "hammer", "--method", "state-oracle", "--results-dir", str(tmp_path / "link" / "r"))
    assert out.returncode == 2 and "is a symlink to nothing" in out.stderr, out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link"]


@pytest.mark.parametrize("argv", [
    ["probe"],
    ["probe", "--seeds", "0"],
    ["probe", "--rows", "clip,vc1,dinov2-base,siglip,sd-vae,theia", "--seeds", "0,1,2", "--out", "results/probe/train-300"],
    ["probe", "--task", "reacher-easy", "--task", "pen,relocate", "--rows", "siglip", "--seeds", "0",
     "--out", "/tmp/a dir", "--weights", "siglip=/tmp/w x/siglip-small"],
    ["probe", "--rows", "backbones", "--train-frames", "all", "--out", "results/probe/train-all"],
])
def test_probe_caption_names_the_command_that_regenerates_it(argv):
    """The "Regenerate:" command in a probe table's caption parses back to the arguments that made it (a table
    made with --seeds 0 does not claim the default seeds)."""
    import shlex

    from bench.cli import build_parser
    from bench.commands.probe import regenerate_command

    parser = build_parser()
    args = parser.parse_args(argv)
    command = shlex.split(regenerate_command(args))
    assert command[0] == "bench" and parser.parse_args(command[1:]) == args
    assert regenerate_command(parser.parse_args(["probe"])) == "bench probe"


def test_quiet_before_the_command_is_the_commands_own_quiet(tmp_path):
    """`bench --quiet table ...` prints what `bench table ... --quiet` does (only the files written)."""
    from bench.provenance import REPO_ROOT

    (tmp_path / "runs").symlink_to(REPO_ROOT / "results" / "runs")
    table = ["table", "table1", "--profile", "small", "--format", "csv", "--results-dir", str(tmp_path)]
    before, after = bench("--quiet", *table), bench(*table, "--quiet")
    assert before.returncode == after.returncode == 0, before.stderr
    assert before.stdout == after.stdout and before.stdout.startswith("wrote ")

