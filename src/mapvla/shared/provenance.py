"""Where a result was made: the machine, the code version and the numerical software, as results files and
benchmarks record them."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess
import sys
from pathlib import Path

__all__ = ["machine_description", "cpu_description", "code_version", "software_versions"]


def _accelerator() -> str:
    # torch is imported only if the caller already did (a benchmark, a trainer): describing the machine
    # must not cost a torch import in light commands
    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_available():
        return ", GPU " + torch.cuda.get_device_name(0)
    return ", no GPU" if torch is not None else ""


#: the widest vector extension first: which SIMD code torch, numpy and mujoco pick (and so their rounding)
_VECTOR_ISA = (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse4_2", "SSE4.2"), ("asimd", "NEON"))


def cpu_description(cpuinfo: str) -> str:
    """The CPU of a ``/proc/cpuinfo`` text: model name, then (family, model, stepping, widest vector ISA).

    A hypervisor may report one model name for several CPU generations ("AMD EPYC"), which compute the same
    rollout with other rounding; family, model and vector extension tell them apart."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            if fields:  # the first processor's block ends at its blank line
                break
            continue
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or fields.get("Hardware") or ""
    flags = set((fields.get("flags") or fields.get("Features") or "").split())  # x86: flags; arm: Features
    ids = (("family", "cpu family"), ("model", "model"), ("stepping", "stepping"))
    parts = [f"{label} {fields[key]}" for label, key in ids if key in fields]
    isa = next((label for flag, label in _VECTOR_ISA if flag in flags), None)
    detail = ", ".join(parts + ([isa] if isa else []))
    return f"{name} ({detail})" if name and detail else name or detail


def machine_description() -> str:
    """One line: CPU (model name, family / model / stepping, widest vector ISA), core count, memory, OS, and the
    GPU when torch sees one."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = cpu_description(f.read()) or cpu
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
