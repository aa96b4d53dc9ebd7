import re

import pytest

from bench.build import resolve_run
from bench.config import override, parse_assignments, split_sections
from bench.errors import UserError
from bench.profiles import PROFILES, get_profile


def test_paper_profile_follows_the_protocol():
    p = get_profile("paper")
    assert (p.image_size, p.epochs, p.eval_every, p.history, p.batch_size, p.lr, p.compression_channels) == \
        (256, 100, 10, 3, 256, 1e-3, 48)
    # LIBERO-Long: LIBERO's own 50 demonstrations per task and 20 evaluation episodes.
    assert p.demos == {"dmc": 5, "metaworld": 5, "adroit": 2, "libero": 50}
    assert p.eval_episodes == {"dmc": 10, "metaworld": 25, "adroit": 25, "libero": 20}
    assert p.eval_epochs() == list(range(10, 101, 10))
    assert p.model_size == "full"


def test_eval_horizon_caps_only_the_named_suites():
    from bench.registry import TASKS

    assert get_profile("paper").eval_horizon_for(TASKS.get("walker-walk")) == 1000  # the protocol: the task's own
    tiny = get_profile("tiny")
    for name in ("walker-walk", "hammer", "pen"):
        task = TASKS.get(name)
        cap = tiny.eval_horizon.get(task.suite, 0)
        assert tiny.eval_horizon_for(task) == (min(cap, task.horizon) if cap else task.horizon)
    longer = override(tiny, {"eval_horizon": '{"dmc": 5000}'})
    assert longer.eval_horizon_for(TASKS.get("walker-walk")) == 1000  # never past the task's horizon
    assert override(tiny, {"eval_horizon": "{}"}).eval_horizon_for(TASKS.get("hammer")) == 500


def test_every_profile_covers_every_suite():
    for p in PROFILES.values():
        assert set(p.demos) >= {"dmc", "metaworld", "adroit"} and set(p.eval_episodes) >= set(p.demos)


def test_override_types_and_rejects_unknown_keys():
    p = override(get_profile("tiny"), {"epochs": "7", "lr": "0.01", "seeds": "3,4", "demos": '{"metaworld": 2}'})
    assert (p.epochs, p.lr, p.seeds, p.demos) == (7, 0.01, (3, 4), {"metaworld": 2})
    with pytest.raises(UserError, match="unknown setting 'epoch'"):
        override(p, {"epoch": 3})
    with pytest.raises(UserError, match="bad value"):
        override(p, {"epochs": "many"})
    with pytest.raises(UserError, match="choose one of"):
        override(p, {"history_fusion": "sum"})


def test_assignments_need_a_section():
    flat = parse_assignments(["profile.epochs=3", "encoder.timestep=100"])
    assert split_sections(flat, ("profile", "encoder")) == {"profile": {"epochs": "3"}, "encoder": {"timestep": "100"}}
    with pytest.raises(UserError):
        split_sections({"epochs": 3}, ("profile",))
    with pytest.raises(UserError):
        parse_assignments(["epochs"])


def test_resolve_run_applies_method_and_user_overrides():
    cfg = resolve_run("hammer", "scr", 1, "tiny", {"profile.epochs": "4", "encoder.timestep": "100"})
    assert cfg.profile.epochs == 4 and cfg.encoder.timestep == 100 and cfg.seed == 1
    assert cfg.overrides() == {"profile.epochs": 4, "encoder.timestep": 100}
    again = resolve_run("hammer", "scr", 1, "tiny", cfg.overrides())
    assert again.to_dict() == cfg.to_dict()


def test_condition_settings_on_a_method_without_condition_fail():
    with pytest.raises(UserError, match="no condition"):
        resolve_run("hammer", "state-oracle", 0, "tiny", {"condition.n_ctx": "8"})


def test_logging_is_off_by_default_and_checked_before_any_work():
    import importlib.util

    cfg = resolve_run("hammer", "scr", 0, "tiny")
    assert not cfg.logging.tensorboard and not cfg.logging.wandb
    if importlib.util.find_spec("wandb") is None:
        with pytest.raises(UserError, match="wandb is not installed"):
            resolve_run("hammer", "scr", 0, "tiny", {"logging.wandb": "true"})


def test_every_profile_passes_its_own_validation():
    from bench.registry import TASKS

    suites = {t.suite for t in TASKS}
    for p in PROFILES.values():
        assert p.validate(suites) is p


@pytest.mark.parametrize("key,value", [
    ("epochs", 0), ("epochs", -1), ("eval_every", 0), ("batch_size", 0), ("batch_size", 1), ("history", 0),
    ("lr", 0.0), ("lr", -1e-3), ("lr", float("nan")), ("image_size", 0), ("image_size", -64), ("eval_workers", 0),
    ("eval_batch", 0), ("compression_channels", 0), ("upstream_batch_size", 1), ("torch_threads", -1), ("seeds", ()),
    ("demos", {"metaworld": 0}), ("eval_episodes", {"dmc": 0}), ("eval_horizon", {"dmc": -5}),
    ("demos", {"metaworld": "five"}),
])
def test_out_of_range_profile_values_are_refused_at_resolve_time(key, value):
    import dataclasses

    bad = dataclasses.replace(get_profile("tiny"), **{key: value})
    with pytest.raises(UserError, match=f"profile.{key}"):
        resolve_run("hammer", "state-oracle", 0, bad)


def test_every_method_resolves_under_every_profile():
    """The registry contract across profiles: a profile's encoder_defaults must suit every encoder that has
    the setting (the paper profile's per-frame noise once failed SD 3's run at resolve time)."""
    from bench.registry import METHODS, TASKS

    for method in METHODS.names():
        task = "libero-study-1" if "libero" in method else "hammer"
        assert TASKS.get(task)
        for profile in PROFILES:
            resolve_run(task, method, 0, profile, check_weights=False)


@pytest.mark.parametrize("setting,expect", [
    ({"encoder.name": "clip"}, "'encoder.name' cannot be set"),
    ({"condition.name": "coop"}, "'condition.name' cannot be set"),
    ({"profile.name": "paper"}, "'profile.name' cannot be set"),
    ({"profile.seeds": "0,0"}, "distinct integer seeds"),
    ({"profile.seeds": str(2**31)}, "distinct integer seeds from 0 to 2147483647"),
    ({"encoder.image_size": "-5"}, "image_size=-5"),
    ({"encoder.image_size": "60"}, "multiple of 8"),
    ({"profile.encoder_settings": '{"sd16": {"weights": "x"}}'}, "did you mean 'sd15'"),
    ({"profile.encoder_settings": '{"sd15": 5}'}, "a mapping of that encoder's settings"),
    ({"profile.encoder_settings": '{"sd15": {"weights": "x"}}'}, "no 'weights': profile 'tiny' builds tiny models"),
    ({"encoder.weights": "x"}, "encoder.weights is not read by profile 'tiny'"),
    ({"profile.encoder_defaults": '{"noize": "per-frame"}'}, "'noize' -- did you mean 'noise'"),
    ({"condition.init_std": "inf"}, "init_std=inf"),
])
def test_identity_and_shape_settings_are_refused_at_resolve_time(setting, expect):
    with pytest.raises(UserError, match=re.escape(expect)):
        resolve_run("hammer", "orca", 0, "tiny", setting, check_weights=False)


def test_seeds_are_bounded_and_named_once():
    with pytest.raises(UserError, match="seeds are integers from 0"):
        resolve_run("hammer", "state-oracle", 2**63 - 1, "tiny")
    from bench.commands.run import parse_seeds

    assert parse_seeds("2,0", (0,)) == [2, 0]
    for bad, expect in (("0,,1", "comma-separated"), ("0,", "comma-separated"), ("0,0", "named twice"),
                        ("99999999999999999999", "from 0 to")):
        with pytest.raises(UserError, match=expect):
            parse_seeds(bad, (0,))


def test_per_suite_keys_must_name_a_suite():
    with pytest.raises(UserError, match="unknown suite 'metawrold' in profile.demos"):
        resolve_run("hammer", "state-oracle", 0, "tiny", {"profile.demos": '{"metawrold": 2, "metaworld": 2}'})


@pytest.mark.parametrize("name,text,expect", [
    ("c.toml", "[profile]\nepochs = 5\n", "is not .json or .yaml"),
    ("C.JSON", '{"profile": {"epochs": "abc"}}', "bad value 'abc' for profile.epochs"),  # read: case-blind suffix
    ("c.yaml", "profile: [1, 2]\n", "section 'profile' is a list, not a mapping"),
    ("c.json", '{"profile": {"epochs": true}}', "bad value True for profile.epochs"),
    ("c.json", '{"profile": {"lr": true}}', "bad value True for profile.lr"),
    ("c.json", '{"profile": {"epochs": 2}, "profile.epochs": 3}', "sets 'profile.epochs' twice"),
    ("c.yaml", "profile: [1, 2\n", "does not parse: expected ',' or ']', but got '<stream end>' at line 2, column 1"),
])
def test_config_files_of_the_wrong_kind_or_shape_are_refused(tmp_path, name, text, expect):
    from bench.config import load_config_file

    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(UserError, match=re.escape(expect)):
        resolve_run("hammer", "state-oracle", 0, "tiny", load_config_file(path))


def test_a_scalar_in_a_config_file_is_a_one_item_list(tmp_path):
    from bench.config import load_config_file

    path = tmp_path / "c.json"
    path.write_text('{"profile": {"seeds": 3}}')  # an int where a tuple is expected (was a TypeError)
    cfg = resolve_run("hammer", "scr", 0, "tiny", load_config_file(path))
    assert cfg.profile.seeds == (3,)


def test_a_dotted_key_in_a_config_file_takes_a_mapping_value(tmp_path):
    from bench.config import load_config_file

    path = tmp_path / "c.json"
    path.write_text('{"profile.demos": {"metaworld": 1}}')  # the form the "not a mapping" error suggests
    assert resolve_run("hammer", "scr", 0, "tiny", load_config_file(path)).profile.demos_for("metaworld") == 1


def test_a_config_folder_or_unreadable_file_is_one_user_error(tmp_path):
    from bench.config import load_config_file

    with pytest.raises(UserError, match="is a folder"):
        load_config_file(tmp_path)
    binary = tmp_path / "c.yaml"
    binary.write_bytes(b"\xff\xfe\x00 not text")
    with pytest.raises(UserError, match="config file"):
        load_config_file(binary)


def test_an_encoder_of_ones_own_on_a_registered_class_reads_its_ancestors_small_weights(monkeypatch):
    """A subclass of SD 1.5's config (say, its features pooled otherwise) needs no SMALL_WEIGHTS entry."""
    import dataclasses

    from bench.build import profile_encoder
    from bench.registry import ENCODERS
    from encoders.sd15 import SD15Config

    @dataclasses.dataclass(frozen=True)
    class PooledSD15(SD15Config):
        pool: int = 2

    ENCODERS._discover()
    monkeypatch.setitem(ENCODERS._entries, "sd15-pooled", PooledSD15(name="sd15-pooled"))
    small = get_profile("small")
    assert profile_encoder("sd15-pooled", small).weights == profile_encoder("sd15", small).weights == "weights/sd15-small"
    assert profile_encoder("state", small).name == "state"  # no ancestor with settings: its own defaults
    monkeypatch.setitem(ENCODERS._entries, "sd15-mine", SD15Config(name="sd15-mine"))  # same class, new name
    assert profile_encoder("sd15-mine", small).weights == "weights/sd15-small"


def test_a_list_setting_takes_json_list_syntax_too():
    """`--set profile.seeds=[0,1]` (a config file's syntax) is `--set profile.seeds=0,1` (was: "bad value '[0'")."""
    as_json = resolve_run("hammer", "scr", 0, "tiny", parse_assignments(["profile.seeds=[0, 1]"])).profile.seeds
    assert as_json == resolve_run("hammer", "scr", 0, "tiny", parse_assignments(["profile.seeds=0,1"])).profile.seeds
    assert as_json == (0, 1)
    with pytest.raises(UserError, match="not a JSON list"):
        resolve_run("hammer", "scr", 0, "tiny", parse_assignments(["profile.seeds=[0,1"]))


def test_a_methods_own_bad_names_and_options_name_the_method_and_its_file(monkeypatch):
    """A new row's typo (an unknown condition, a misspelt option) says which method and file it came from;
    a user's own --set typo stays the user's."""
    from bench.methods import Method
    from bench.registry import METHODS

    METHODS.names()  # discovered first, so the rows below are not overwritten by discovery
    rows = {"bad-cond": Method("bad-cond", "sd15", "text-simpel"),
            "bad-option": Method("bad-option", "sd15", "text-simple", condition_options={"promt": "x"})}
    for name, row in rows.items():
        monkeypatch.setitem(METHODS._entries, name, row)
        monkeypatch.setitem(METHODS._modules, name, "bench.methods.mine")
    with pytest.raises(UserError) as e:
        resolve_run("hammer", "bad-cond", 0, check_weights=False)
    assert e.value.problem.startswith("method 'bad-cond' (registered in bench.methods.mine): unknown condition "
                                      "'text-simpel'")
    with pytest.raises(UserError) as e:
        resolve_run("hammer", "bad-option", 0, check_weights=False)
    assert e.value.problem.startswith("method 'bad-option' (registered in bench.methods.mine): unknown setting "
                                      "'condition.promt'")
    with pytest.raises(UserError) as e:
        resolve_run("hammer", "text-simple", 0, "tiny", {"condition.promt": "x"}, check_weights=False)
    assert e.value.problem.startswith("unknown setting 'condition.promt'")
    with pytest.raises(UserError) as e:  # the profile's own encoder settings are the profile's, not the method's
        resolve_run("hammer", "scr", 0, "tiny", {"profile.encoder_settings": {"sd15": {"bogus": 1}}}, check_weights=False)
    assert not e.value.problem.startswith("method"), e.value.problem
    with pytest.raises(UserError) as e:  # a pairing made on the command line (--cond) is the user's own typo
        resolve_run("hammer", "sd15+text-simpel", 0, check_weights=False)
    assert e.value.problem.startswith("unknown condition 'text-simpel'") and "?" not in e.value.problem
