"""What every result carries: device, threads, versions, git revision (lm-evaluation-harness habit)."""
from __future__ import annotations

import datetime
import importlib.metadata as md
import os
import platform
import subprocess

import torch

PACKAGES = ("torch", "numpy", "robosuite", "metaworld", "mujoco", "gymnasium", "rerun-sdk", "pandas", "transformers")


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_revision() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except Exception:  # noqa: BLE001
        return "unknown"


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            out[p] = "not installed"
    return out


def device_name(device: str = "cpu") -> str:
    if str(device).startswith("cuda"):
        return f"cuda: {torch.cuda.get_device_name(device)} (host cpu: {cpu_model()})"
    return f"cpu: {cpu_model()}"


def environment(threads: int | None = None, device: str = "cpu") -> dict:
    """`threads`: the torch threads the timed code ran with, where that is not this process's setting (workers);
    `device`: where the models ran."""
    return {"device": device_name(device), "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads() if threads is None else threads,
            "git_revision": git_revision(), "versions": versions(), "platform": platform.platform(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def footer(env: dict, threads: int | None = None) -> str:
    v = env["versions"]
    threads = env["torch_threads"] if threads is None else threads
    return (f"Measured on {env['device']}, {threads} torch thread(s) per process, torch {v['torch']}, "
            f"git {env['git_revision'][:12]}, {env['date']}.")
