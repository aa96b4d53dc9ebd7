"""Contract tests over every registered entry: a new task, encoder, condition or method is tested the day
it is added."""
import dataclasses
import subprocess
import sys

import pytest

from bench.errors import UserError
from bench.registry import CONDITIONS, ENCODERS, METHODS, TASKS, Registry

REGISTRIES = {"task": TASKS, "encoder": ENCODERS, "condition": CONDITIONS, "method": METHODS}
ENTRIES = [(kind, name) for kind, reg in REGISTRIES.items() for name in reg.names()]


@pytest.mark.parametrize("kind,name", ENTRIES, ids=[f"{k}:{n}" for k, n in ENTRIES])
def test_entry_is_a_frozen_typed_config_found_by_name(kind, name):
    entry = REGISTRIES[kind].get(name)
    assert dataclasses.is_dataclass(entry) and entry.name == name
    field = dataclasses.fields(entry)[0].name
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(entry, field, getattr(entry, field))


@pytest.mark.parametrize("name", METHODS.names())
def test_method_points_at_registered_parts_that_fit(name):
    method = METHODS.get(name)
    encoder = ENCODERS.get(method.encoder)
    if method.condition is not None:
        assert method.condition in CONDITIONS, f"{name}: condition {method.condition} is not registered"
        assert type(encoder).takes_context, f"{name}: {method.encoder} takes no context for {method.condition}"
    for key in method.encoder_options:
        assert key in {f.name for f in dataclasses.fields(encoder)}, f"{name}: encoder option {key}"
    assert method.label, f"{name} needs a table label"


@pytest.mark.parametrize("name", TASKS.names())
def test_task_declares_its_protocol(name):
    task = TASKS.get(name)
    assert task.suite in ("dmc", "metaworld", "adroit", "libero")
    assert task.horizon > 0 and task.camera != "" and task.prompt_name and task.caption
    assert task.metric in ("success_final", "success_steps", "return_div10")
    assert task.metric_rule()


@pytest.mark.parametrize("name", [n for n in ENCODERS.names() if type(ENCODERS.get(n)).uses_pixels])
def test_encoder_refuses_unknown_model_size_before_building(name):
    """The build template (encoders.base.EncoderConfig.build) checks the size before any weights are made."""
    with pytest.raises(UserError, match="model_size"):
        ENCODERS.get(name).build("huge")


def test_unknown_name_names_close_matches():
    with pytest.raises(UserError) as e:
        TASKS.get("drawer-opn")
    assert "drawer-open" in e.value.fix


def test_register_rejects_conflicting_duplicates():
    reg = Registry("thing", "bench.methods")

    @dataclasses.dataclass(frozen=True)
    class Thing:
        name: str
        size: int = 1

    reg.register(Thing("a"))
    reg.register(Thing("a"))  # the same config again is fine (re-import)
    with pytest.raises(UserError) as e:
        reg.register(Thing("a", size=2))
    assert "thing 'a' is registered twice by test_registry" in e.value.problem


def test_a_name_taken_by_another_plugin_names_both_files_and_not_the_rename_fix(tmp_path, monkeypatch):
    """A new file registering a shipped name: both modules named, and the fix is another name, not the
    import-error fix of renaming a file with '_' (which would drop the shipped file's entries)."""
    entry = "import dataclasses\nfrom {pkg} import REG, add\n@dataclasses.dataclass(frozen=True)\nclass T:\n" \
            "    name: str\n    size: int = {size}\nREG.register(T('scr'))\n"
    package = _plugin_package(tmp_path, monkeypatch, {})
    (tmp_path / package / "__init__.py").write_text(
        "from bench.registry import Registry\nREG = Registry('method', __name__, 'list them with `bench list methods`')\n"
        "def add(entry):  # a shared helper that registers: the plugin importing it is still the one named\n"
        "    REG.register(entry)\n")
    (tmp_path / package / "a_shipped.py").write_text(entry.format(pkg=package, size=1))
    (tmp_path / package / "mine.py").write_text(entry.format(pkg=package, size=2).replace("REG.register(", "add("))
    import importlib

    reg = importlib.import_module(package).REG
    with pytest.raises(UserError) as e:
        reg.names()
    assert e.value.problem == ("method 'scr' is registered by myplugins.a_shipped and by myplugins.mine, "
                               "with different configs")
    assert e.value.fix == "give the new one another name (list them with `bench list methods`)"


def test_an_entry_missing_a_hook_is_refused_when_registered_not_when_a_run_calls_it():
    from conditions.base import ConditionConfig
    from encoders.base import EncoderConfig

    @dataclasses.dataclass(frozen=True)
    class Typo(ConditionConfig):
        def bulid(self, inputs):  # the misspelt build: the base's abstract one stays
            return None

    with pytest.raises(UserError) as e:
        Registry("condition", "bench.methods").register(Typo(name="typo"))
    assert e.value.problem == "condition 'typo' (Typo in test_registry) defines no build"

    @dataclasses.dataclass(frozen=True)
    class NoWrap(EncoderConfig):
        def build_tiny(self, seed):
            return None

    @dataclasses.dataclass(frozen=True)
    class Nothing(EncoderConfig):
        pass

    @dataclasses.dataclass(frozen=True)
    class OwnBuild(EncoderConfig):  # as encoders/state.py: its own build needs no hooks
        def build(self, model_size, seed=0):
            return None

    reg = Registry("encoder", "bench.methods")
    with pytest.raises(UserError) as e:
        reg.register(NoWrap(name="nowrap"))
    assert e.value.problem.endswith("defines no wrap")
    with pytest.raises(UserError) as e:
        reg.register(Nothing(name="nothing"))
    assert e.value.problem.endswith("defines no wrap or build_tiny")
    assert reg.register(OwnBuild(name="own")).name == "own"

    @dataclasses.dataclass(frozen=True)
    class FullOnly(EncoderConfig):  # real weights only (no tiny stand-in): runs under the small and paper profiles
        def load_full(self):
            return None, "disk"

        def wrap(self, parts, weights_id):
            return None

    assert reg.register(FullOnly(name="full-only")).name == "full-only"


def test_every_registered_entry_defines_its_hooks():
    from bench.registry import contract_gaps

    for reg in (CONDITIONS, ENCODERS):
        for entry in reg:
            assert contract_gaps(entry) == [], entry.name


def test_discovery_imports_no_heavy_library():
    """Entry modules keep diffusers, transformers, simulators etc. inside build(): listing stays light."""
    code = (
        "import sys\n"
        "from bench.registry import TASKS, ENCODERS, CONDITIONS, METHODS\n"
        "[r.names() for r in (TASKS, ENCODERS, CONDITIONS, METHODS)]\n"
        "heavy = [m for m in ('diffusers', 'transformers', 'open_clip', 'timm', 'dm_control', 'metaworld',"
        " 'gymnasium_robotics', 'mujoco', 'ray', 'submitit', 'matplotlib') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"registry discovery imported {out}"


def _plugin_package(tmp_path, monkeypatch, files: dict[str, str]) -> str:
    pkg = tmp_path / "myplugins"  # a fresh package per test: sys.modules keeps an earlier test's "myplugins"
    pkg.mkdir()
    for cached in [m for m in sys.modules if m == "myplugins" or m.startswith("myplugins.")]:
        monkeypatch.delitem(sys.modules, cached)
    (pkg / "__init__.py").write_text("")
    for name, text in files.items():
        (pkg / name).write_text(text)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "myplugins"


def test_a_plugin_that_fails_to_import_is_one_error_naming_its_file_and_line(tmp_path, monkeypatch):
    package = _plugin_package(tmp_path, monkeypatch, {"good.py": "X = 1\n", "broken.py": "X = 1\nimport no_such_lib_q\n"})
    reg = Registry("condition", package)
    with pytest.raises(UserError) as e:
        reg.names()
    assert "condition plugin myplugins.broken failed to import: ModuleNotFoundError" in e.value.problem
    assert f"{tmp_path / 'myplugins' / 'broken.py'}:2" in e.value.problem and "leading '_'" in e.value.fix
    with pytest.raises(UserError):  # not half-discovered: asked again, it says so again
        reg.get("anything")


def test_a_plugin_error_names_the_plugins_own_line(tmp_path, monkeypatch):
    """A SyntaxError at its place; an error inside a library the plugin imports at the plugin's import line."""
    (tmp_path / "deeplib").mkdir()
    (tmp_path / "deeplib" / "__init__.py").write_text("raise RuntimeError('lib is broken')\n")
    package = _plugin_package(tmp_path, monkeypatch, {"syn.py": "x = 1\ndef (:\n", "uses.py": "y = 2\nimport deeplib\n"})
    with pytest.raises(UserError) as e:
        Registry("condition", package).names()  # uses.py's turn comes after syn.py's: syn.py fails first
    assert "SyntaxError" in e.value.problem and f"{tmp_path / 'myplugins' / 'syn.py'}:2" in e.value.problem
    assert e.value.problem.count("syn.py") == 1  # the place once, not also SyntaxError's "(syn.py, line 2)"
    (tmp_path / "myplugins" / "syn.py").unlink()
    with pytest.raises(UserError) as e:
        Registry("condition", package).names()
    assert "RuntimeError: lib is broken" in e.value.problem and f"{tmp_path / 'myplugins' / 'uses.py'}:2" in e.value.problem


def test_a_grid_of_ones_own_is_one_file_in_bench_grids():
    """bench/grids is a plugin package like conditions/: the paper's grids in __init__, any other file found."""
    import bench.grids
    from bench.grids import GRIDS

    assert hasattr(bench.grids, "__path__") and GRIDS.package == "bench.grids"
    assert GRIDS.names()[:2] == ["table1", "table2"]  # the paper's order, not alphabetical


def test_a_record_made_with_an_uncommitted_plugin_file_says_dirty(tmp_path, monkeypatch):
    from bench import provenance

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    monkeypatch.setattr(provenance, "REPO_ROOT", tmp_path)

    def commit():
        provenance.git_commit.cache_clear()
        return provenance.git_commit()

    try:
        assert not commit().endswith("-dirty")
        (tmp_path / "seed0.json").write_text("{}")  # a new record is not code
        assert not commit().endswith("-dirty")
        (tmp_path / "mine.py").write_text("y = 2\n")  # a new plugin is
        assert commit().endswith("-dirty")
    finally:
        provenance.git_commit.cache_clear()
