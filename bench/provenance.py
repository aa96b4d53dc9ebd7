"""What a result depends on beyond its config: package versions, git commit, machine, render settings."""
from __future__ import annotations

import functools
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

#: Packages whose versions change results; pinned in pyproject.toml and recorded in every record.
PINNED = ("mujoco", "dm-control", "metaworld", "gymnasium", "gymnasium-robotics", "robosuite", "libero")
RECORDED = PINNED + ("torch", "torchvision", "diffusers", "transformers", "open_clip_torch", "timm", "numpy")

REPO_ROOT = Path(__file__).resolve().parent.parent


@functools.lru_cache(maxsize=None)
def package_versions() -> dict[str, str]:
    out = {}
    for name in RECORDED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


@functools.lru_cache(maxsize=None)
def git_commit() -> str:
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        # A new plugin file (conditions/mine.py) is code the commit lacks; new records and caches are not.
        dirty = dirty or subprocess.run(["git", "ls-files", "--others", "--exclude-standard", "--", "*.py"],
                                        cwd=REPO_ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        return (commit or "unknown") + ("-dirty" if dirty and commit else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def cpu_model() -> str:
    """The CPU's model name: fp32 kernels differ in their last bits between CPU models (the committed small
    records, made on machines with AMX-BF16, do not reproduce bit for bit on an AMD EPYC), so a record says which."""
    try:
        for line in open("/proc/cpuinfo", encoding="utf-8", errors="replace"):
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def cpu_capability() -> str:
    """The vector ISA this machine's float kernels dispatch to (AVX512, AVX2, ...; torch's name for it): numpy's
    BLAS and torch pick their code by CPU, so results through them are bit-exact only between equal ones."""
    import torch

    return str(torch.backends.cpu.get_cpu_capability())


def machine() -> dict[str, str]:
    import torch

    device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_capability": cpu_capability(),
        "cpus": str(os.cpu_count()),
        "device": device,
        "python": platform.python_version(),
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
    }
