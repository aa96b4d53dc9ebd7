"""The device path (profile.device, --device, bench/device.py) on a CPU machine: "auto" resolves to the CPU
and is the default run, "cuda" without CUDA stops before any work, a run with the device named gives the
default run's numbers bit for bit, and a training step never reads a device value on the host."""
import contextlib

import pytest
import torch

import bench.device
import bench.train
from bench.build import resolve_run
from bench.cli import main
from bench.device import device_key, resolve_device, to_device
from bench.errors import UserError
from bench.runkey import RunKey
from bench.runner import run_one

#: A tiny pixel run cut to seconds: one demo, one epoch of 5 steps, one 20-step evaluation episode.
QUICK = {"profile.epochs": 1, "profile.eval_every": 1, "profile.demos": {"metaworld": 1},
         "profile.eval_episodes": {"metaworld": 1}, "profile.eval_horizon": {"metaworld": 20},
         "profile.steps_per_epoch": 5, "profile.upstream_steps_per_epoch": 2}


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(bench.device, "cuda_available", lambda: False)


def test_auto_resolves_to_the_machine_and_keeps_the_default_identity(no_cuda, monkeypatch):
    assert resolve_device("auto") == "cpu" and resolve_device("cpu") == "cpu"
    default = resolve_run("hammer", "scr", 0, "tiny")
    auto = resolve_run("hammer", "scr", 0, "tiny", {"profile.device": "auto"})
    assert default.profile.device == auto.profile.device == "cpu"
    assert "profile.device" not in auto.overrides() and RunKey.of(auto) == RunKey.of(default)
    assert device_key("cpu") == {}  # CPU cache keys are those of the code before devices existed
    monkeypatch.setattr(bench.device, "cuda_available", lambda: True)
    gpu = resolve_run("hammer", "scr", 0, "tiny", {"profile.device": "auto"})
    assert gpu.profile.device == "cuda" and gpu.overrides()["profile.device"] == "cuda"
    assert RunKey.of(gpu).label != RunKey.of(default).label  # CUDA floats: a run of its own
    assert device_key("cuda") == {"device": "cuda"}


def test_cuda_without_cuda_is_a_user_error_before_any_work(no_cuda, capsys, tmp_path):
    with pytest.raises(UserError, match="no CUDA device") as e:
        resolve_device("cuda")
    assert "--device cpu" in e.value.fix
    # Only reading a cuda run's config (a sweep plan, a table) does not need CUDA here.
    assert resolve_run("hammer", "scr", 0, "tiny", {"profile.device": "cuda"}, check_weights=False).profile.device == "cuda"
    for argv in (["run", "--task", "hammer", "--method", "scr", "--device", "cuda"],
                 ["sweep", "table1", "--device", "cuda"]):
        assert main([*argv, "--results-dir", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert "no CUDA device" in err and "--device cpu" in err
    assert not any(tmp_path.iterdir())  # no record, no checkpoint: nothing ran
    assert main(["run", "--task", "hammer", "--method", "scr", "--device", "tpu"]) == 2
    assert "invalid choice: 'tpu'" in capsys.readouterr().err


def test_to_device_keeps_cpu_tensors_as_they_are():
    x = torch.arange(6.0)
    assert to_device(x, "cpu") is x and to_device(x, torch.device("cpu")) is x


@contextlib.contextmanager
def count_host_reads():
    """Counts the Python-level ways of reading a tensor's value on the host (each a device sync on CUDA)."""
    calls: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        for name in ("item", "tolist", "numpy", "__float__", "__int__", "__bool__", "__index__"):
            def counted(self, *a, _real=getattr(torch.Tensor, name), _name=name, **k):
                calls.append(_name)
                return _real(self, *a, **k)

            mp.setattr(torch.Tensor, name, counted)
        torch.ones(1).item()  # the instrumentation is live: this one is counted, then dropped
        assert calls == ["item"]
        calls.clear()
        yield calls


def synthetic_data(cfg, encoder, condition, n: int) -> tuple:
    """DemoTensors of ``n`` random frames as ``bench.data.build_tensors`` holds them (no simulator)."""
    from bench.data import DemoTensors, frame_features, history_index

    g = torch.Generator().manual_seed(0)
    size = cfg.profile.image_size
    frames = torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8, generator=g)
    learnable = condition is not None and not condition.static
    with torch.no_grad():
        enc = encoder.prepare(frames) if learnable else frame_features(encoder, condition, frames)
        cond = condition.prepare(frames) if learnable else None
        shape = tuple(frame_features(encoder, condition, frames[:1]).shape[1:])
    data = DemoTensors(enc, cond, torch.randn(n, cfg.task.proprio_dim, generator=g), torch.randn(n, 4, generator=g),
                       history_index([n // 2, n - n // 2], cfg.profile.history), not learnable)
    return data, shape


def test_naming_the_device_gives_the_default_run_bit_for_bit(no_cuda, tmp_path, monkeypatch):
    monkeypatch.setenv("ORCA_CACHE", str(tmp_path / "default-cache"))  # each run computes its own features
    default = run_one("hammer", "scr", 0, "tiny", QUICK, tmp_path / "default")
    assert default["status"] == "ok", default.get("error")
    monkeypatch.setenv("ORCA_CACHE", str(tmp_path / "cpu-cache"))
    named = run_one("hammer", "scr", 0, "tiny", {**QUICK, "profile.device": "cpu"}, tmp_path / "cpu")
    assert named["status"] == "ok", named.get("error")
    assert named["evaluations"] == default["evaluations"] and named["train"]["loss"] == default["train"]["loss"]
    assert named["profile"] == default["profile"] and named["config"]["profile"]["device"] == "cpu"


@pytest.mark.parametrize("method", ["scr", "coop"])  # cached features; a learnable condition (U-Net backward)
def test_training_steps_never_read_the_device(method):
    from bench.build import build_agent, build_condition, build_encoder
    from bench.train import make_optimizer, train_steps

    cfg = resolve_run("hammer", method, 0, "tiny")
    encoder = build_encoder(cfg)
    condition = build_condition(cfg, encoder, lambda: None)
    data, shape = synthetic_data(cfg, encoder, condition, 12)
    agent = build_agent(cfg, encoder, condition, shape, 4)
    optimizer = make_optimizer(agent, 1e-3)
    with count_host_reads() as calls:
        steps = train_steps(agent, data, optimizer, 4, 0, 1)  # one epoch: 3 steps
    assert len(steps) == 3 and not any(loss.requires_grad for loss, _ in steps)
    assert calls == []  # no .item() / float() / bool() / .tolist() inside the steps
    with count_host_reads() as calls:
        bench.train.train_epoch(agent, data, optimizer, 4, 0, 2)
    assert calls == ["tolist"]  # the epoch's loss: one read, after its steps


def test_compile_runs_a_tiny_step(tmp_path):
    if not hasattr(torch, "compile"):
        pytest.skip("torch.compile is not available in this torch")
    from bench.build import build_agent
    from bench.data import DemoTensors
    from bench.train import make_optimizer, train_epoch

    cfg = resolve_run("hammer", "state-oracle", 0, "tiny", {"profile.compile": True})
    g = torch.Generator().manual_seed(0)
    n, dim, act = 8, cfg.task.proprio_dim + 4, 4
    data = DemoTensors(torch.randn(n, dim, generator=g), None, torch.randn(n, cfg.task.proprio_dim, generator=g),
                       torch.randn(n, act, generator=g), torch.arange(n)[:, None].repeat(1, cfg.profile.history),
                       cached_features=True)
    encoder = torch.nn.Identity()
    agent = build_agent(cfg, encoder, None, (dim,), act)
    eager = build_agent(resolve_run("hammer", "state-oracle", 0, "tiny"), encoder, None, (dim,), act)
    assert agent.policy._compiled_call_impl is not None and eager.policy._compiled_call_impl is None
    assert set(agent.trainable_state()) == set(eager.trainable_state())  # checkpoints load either way
    try:
        loss = train_epoch(agent, data, make_optimizer(agent, 1e-3), 8, 0, 1, steps=1)
    except Exception as e:  # noqa: BLE001 - no working compiler toolchain here is not this code's failure
        if "compiler" in str(e).lower() or "InductorError" in type(e).__name__:
            pytest.skip(f"torch.compile cannot build kernels here: {type(e).__name__}")
        raise
    expected = train_epoch(eager, data, make_optimizer(eager, 1e-3), 8, 0, 1, steps=1)
    assert loss == pytest.approx(expected, rel=1e-4)
