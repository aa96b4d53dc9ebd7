"""Importing CortexBench pickles: the official layout is stored and read back; code in a pickle never runs."""
from __future__ import annotations

import os
import pickle
import re

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from bench.errors import UserError  # noqa: E402
from suites.cortexbench import convert_paths, import_pickle, load_imported, safe_load  # noqa: E402


def _paths(n=2, t=5, a=2, d=6, hw=8, dmc=True, rng=None):
    rng = rng or np.random.default_rng(0)
    out = []
    for i in range(n):
        p = {"images": rng.integers(0, 255, (t + i, hw, hw, 3), dtype=np.uint8),
             "actions": rng.uniform(-1, 1, (t + i, a)).astype(np.float32),
             "rewards": rng.uniform(0, 1, (t + i,)),
             "observations": rng.normal(size=(t + i, d)),
             "env_infos": ({"internal_state": rng.normal(size=(t + i, 18))} if dmc
                           else {"proprio": rng.normal(size=(t + i, 24))})}
        if not dmc:
            p["init_state_dict"] = {"qpos": rng.normal(size=30), "qvel": rng.normal(size=30),
                                    "desired_orien": rng.normal(size=4)}
        out.append(p)
    return out


@pytest.fixture()
def demos_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("ORCA_DEMOS_DIR", str(tmp_path / "demos"))
    return tmp_path


def test_import_official_layout_round_trip(demos_dir):
    paths = _paths()
    f = demos_dir / "dmc_reacher_easy-v1.pickle"
    f.write_bytes(pickle.dumps(paths, protocol=4))
    d = import_pickle(f, "reacher-easy")
    assert (demos_dir / "demos" / "imported" / "reacher-easy.npz").exists()
    back = load_imported("reacher-easy")
    assert len(back) == 2 and back.lengths.tolist() == [5, 6]
    assert back.meta["checksum"] == d.meta["checksum"]
    for e, p in enumerate(paths):
        ep = back.episode(e)
        np.testing.assert_array_equal(ep["images"], p["images"])
        np.testing.assert_allclose(ep["actions"], p["actions"])
        np.testing.assert_allclose(ep["rewards"], p["rewards"].astype(np.float32))
        np.testing.assert_allclose(ep["observations"], p["observations"].astype(np.float32))
        np.testing.assert_array_equal(ep["internal_state"], p["env_infos"]["internal_state"])
    assert back.meta["returns"] == pytest.approx([float(p["rewards"].astype(np.float32).sum()) for p in paths])


def test_adroit_init_state_and_proprio_are_kept():
    paths = _paths(a=24, d=45, dmc=False)
    arrays = convert_paths(safe_load(pickle.dumps(paths)), action_dim=24)
    assert arrays["proprio"].shape == (11, 24)
    assert arrays["init_qpos"].shape == (2, 30) and arrays["init_desired_orien"].shape == (2, 4)
    np.testing.assert_array_equal(arrays["init_qvel"][1], paths[1]["init_state_dict"]["qvel"])


def test_numpy1_pickles_load():
    a = np.arange(6.0).reshape(2, 3)
    raw = pickle.dumps(a, protocol=2)
    assert b"numpy._core.multiarray" in raw or b"numpy.core.multiarray" in raw
    old = raw.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")  # as numpy 1.x writes it
    np.testing.assert_array_equal(safe_load(old), a)


def test_wrong_action_size_is_a_user_error(demos_dir):
    f = demos_dir / "x.pickle"
    f.write_bytes(pickle.dumps(_paths(a=3)))
    with pytest.raises(UserError, match="3 dimensions, the task has 2"):
        import_pickle(f, "reacher-easy")


def test_not_a_list_of_paths_is_a_user_error():
    with pytest.raises(UserError, match="list of paths"):
        convert_paths(safe_load(pickle.dumps({"images": 1})))
    with pytest.raises(UserError, match="lacks"):
        convert_paths(safe_load(pickle.dumps([{"images": np.zeros((1, 2, 2, 3), np.uint8)}])))


@pytest.mark.parametrize("change,expect", [
    (lambda p: p.update(observations=np.zeros(7)), "'observations' has shape (7,)"),
    (lambda p: p["env_infos"].update(internal_state=np.zeros(4)), "'internal_state' has shape (4,)"),
    (lambda p: p.update(images=np.zeros((0, 8, 8, 3), np.uint8), actions=np.zeros((0, 2), np.float32)), "images are"),
    (lambda p: p.update(images=np.zeros((5, 0, 0, 3), np.uint8)), "images are uint8 (5, 0, 0, 3)"),
    (lambda p: p.update(images=np.zeros((4, 8, 8, 3), np.uint8)), "4 images and 5 actions"),
    (lambda p: p.update(env_infos=[1, 2]), "env_infos is a list, not a dict"),
    (lambda p: p["actions"].__setitem__((0, 0), np.nan), "'actions' holds NaN or infinite values"),
    (lambda p: p.update(rewards=np.full(5, np.inf)), "'rewards' holds NaN or infinite values"),
])
def test_malformed_paths_are_user_errors_naming_the_field(change, expect):
    paths = _paths(n=1)
    change(paths[0])
    with pytest.raises(UserError, match=re.escape(expect)):
        convert_paths(safe_load(pickle.dumps(paths)), action_dim=2)


def test_a_corrupt_imported_file_is_refused_before_a_run(demos_dir, capsys):
    from bench.cli import main

    f = demos_dir / "x.pickle"
    f.write_bytes(pickle.dumps(_paths(n=1, hw=64)))
    import_pickle(f, "cheetah-run", check_env=False)
    npz = demos_dir / "demos" / "imported" / "cheetah-run.npz"
    npz.write_bytes(npz.read_bytes()[:100])
    results = demos_dir / "results"
    rc = main(["run", "--task", "cheetah-run", "--method", "scr", "--demos", "imported", "--seeds", "0",
               "--set", 'profile.demos={"dmc": 1, "metaworld": 1, "adroit": 1, "libero": 1}', "--results-dir", str(results)])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot read imported demonstrations" in err and "Traceback" not in err, err
    assert not [p for p in results.rglob("*") if p.is_file()], "no record written"


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalEvil:
    def __reduce__(self):
        return (eval, ("__import__('os').getcwd()",))


def test_malicious_pickle_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"
    raw = pickle.dumps([{"images": _Evil(marker), "actions": np.zeros((1, 2))}])
    with pytest.raises(UserError, match=r"refused to load global '(posix|nt|os)\.system'"):
        safe_load(raw)
    assert not marker.exists()
    with pytest.raises(UserError, match=r"refused to load global 'builtins\.eval'"):
        safe_load(pickle.dumps(_EvalEvil()))
    # An arbitrary class (here one of this module) is refused too, by name.
    with pytest.raises(UserError, match="_Evil"):
        safe_load(pickle.dumps(_Evil))


def test_cli_refuses_malicious_file_with_one_line(demos_dir, capsys):
    from bench.cli import main

    marker = demos_dir / "pwned"
    f = demos_dir / "evil.pickle"
    f.write_bytes(pickle.dumps([_Evil(marker)]))
    assert main(["demos", "import", str(f), "--task", "reacher-easy"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith(f"bench: error: {str(f)!r}: refused to load global") and len(err) == 2
    assert not marker.exists()
    assert not (demos_dir / "demos" / "imported" / "reacher-easy.npz").exists()


def _reduce_pickle(module: str, name: str, arg: bytes) -> bytes:
    """A protocol-2 pickle calling ``module.name(arg)``: GLOBAL, the argument, TUPLE1, REDUCE, STOP."""
    return b"\x80\x02c" + module.encode() + b"\n" + name.encode() + b"\n" + arg + b"\x85R."


@pytest.mark.parametrize("raw,what", [
    # bytearray(2**40): 30 bytes asking for a terabyte (before: 1.15 GB taken for 2**30 before anything ran).
    (_reduce_pickle("builtins", "bytearray", b"\x8a\x06\x00\x00\x00\x00\x00\x01"), "bytearray"),
    (_reduce_pickle("builtins", "bytes", b"J\x00\x00\x00\x40"), "bytes"),
    # list(range(2**30)): range is lazy, the list is not.
    (b"\x80\x02cbuiltins\nlist\ncbuiltins\nrange\nJ\x00\x00\x00\x40\x85R\x85R.", "list"),
    # An array of shape (2**40,) from numpy's own reconstruction helper.
    (b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\n\x8a\x06\x00\x00\x00\x00\x00\x01\x85"
     b"C\x01b\x87R.", "_reconstruct"),
])
def test_allocations_a_pickle_asks_for_are_bounded_before_they_happen(raw, what):
    import resource
    import time

    assert len(raw) < 80
    t0 = time.time()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(UserError, match=f"asks {what} to allocate") as e:
        safe_load(raw)
    assert "bytes" in e.value.problem and time.time() - t0 < 1
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 50_000  # KiB: nothing was allocated


def test_a_declared_length_past_the_end_is_refused_before_allocating():
    import struct

    # BINBYTES8 declaring 8 GiB followed by 3 bytes: the C unpickler would allocate the 8 GiB first.
    raw = b"\x80\x04\x8e" + struct.pack("<Q", 8 << 30) + b"abc."
    with pytest.raises(UserError, match="could not read the pickle"):
        safe_load(raw)
    with pytest.raises(UserError, match="could not read the pickle"):
        safe_load(pickle.dumps(_paths())[:-40])  # a truncated real file


def test_bounds_leave_real_files_alone():
    paths = _paths(n=3, hw=16)
    for protocol in (2, 4, 5):
        back = safe_load(pickle.dumps(paths, protocol=protocol))
        np.testing.assert_array_equal(back[2]["images"], paths[2]["images"])
    assert safe_load(pickle.dumps([bytearray(b"ab"), {1, 2}, frozenset({3}), np.float32(2.5), (1, 2)],
                                  protocol=2)) == [bytearray(b"ab"), {1, 2}, frozenset({3}), np.float32(2.5), (1, 2)]
