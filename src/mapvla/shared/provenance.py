"""Where a result was made: the machine, the code version and the numerical software, as results files and
benchmarks record them."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess
import sys
from pathlib import Path

__all__ = ["machine_description", "code_version", "software_versions"]


def _accelerator() -> str:
    # torch is imported only if the caller already did (a benchmark, a trainer): describing the machine
    # must not cost a torch import in light commands
    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_available():
        return ", GPU " + torch.cuda.get_device_name(0)
    return ", no GPU" if torch is not None else ""


def machine_description() -> str:
    """One line: CPU model, core count, memory, OS, and the GPU when torch sees one."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo", encoding="utf-8") as f:
            kb = int(f.readline().split()[1])
            mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    return f"{cpu}, {os.cpu_count()} cores{mem}, {platform.system()} {platform.release()}{_accelerator()}"


def code_version(root: str | os.PathLike | None = None) -> str:
    """The git commit of the source tree (``+dirty`` with uncommitted changes), or ``unknown``."""
    cwd = Path(root) if root is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5, cwd=cwd
        ).stdout.strip()
        if not head:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=5, cwd=cwd
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


#: the distributions whose arithmetic reaches a result: simulation (mujoco, robosuite), policy (torch, numpy),
#: stored frames (av, opencv). A rollout or a collected episode that differs between two machines is told apart
#: as "other software" or "same software, other CPU" only if both are recorded.
SOFTWARE = ("numpy", "torch", "mujoco", "robosuite", "av", "opencv-python", "safetensors")


def software_versions() -> dict[str, str]:
    """Python and the installed versions of :data:`SOFTWARE` (``absent`` for one not installed), read from the
    package metadata: nothing is imported."""
    out = {"python": platform.python_version()}
    for name in SOFTWARE:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out
