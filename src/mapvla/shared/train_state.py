"""One save/load of an optimisation run's state, for policy training and prompt tuning alike.

The state is a safetensors file (named tensors, optimiser moments as ``opt.<param>.<name>``, the
torch generator's state as ``rng``) and a JSON file (step, optimiser param groups, and whatever
``meta`` the caller uses to refuse resuming a run started with other settings).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import torch

from mapvla.shared.io import commit, dumps, save_tensors, write_text

__all__ = ["RunStateError", "save_run_state", "load_run_state", "check_meta", "has_run_state"]


class RunStateError(ValueError):
    """A stored run state that cannot be resumed with the settings given."""


def save_run_state(
    folder: str | os.PathLike,
    name: str,
    tensors: Mapping[str, torch.Tensor],
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
    info: Mapping,
) -> None:
    """Write ``<name>.safetensors`` and ``<name>.json`` in ``folder`` atomically (tensors first, JSON last)."""
    folder = Path(folder)
    t = dict(tensors)
    st = opt.state_dict()
    for pid, s in st["state"].items():
        for key, val in s.items():
            t[f"opt.{pid}.{key}"] = torch.as_tensor(val)
    t["rng"] = gen.get_state()
    arrays, meta = folder / f"{name}.safetensors", folder / f"{name}.json"
    save_tensors(arrays, t, commit_now=False)
    write_text(meta.with_name(meta.name + ".tmp"), dumps(dict(info, param_groups=st["param_groups"]), 1))
    commit([arrays, meta])


def load_run_state(
    folder: str | os.PathLike, name: str, opt: torch.optim.Optimizer, gen: torch.Generator
) -> tuple[dict[str, torch.Tensor], dict]:
    """Restore the optimiser and the generator; return the other tensors and the JSON info."""
    from safetensors.torch import load_file

    folder = Path(folder)
    info = json.loads((folder / f"{name}.json").read_text(encoding="utf-8"))
    t = load_file(str(folder / f"{name}.safetensors"))
    state: dict = {}
    rest = {}
    for k, v in t.items():
        if k.startswith("opt."):
            _, pid, key = k.split(".", 2)
            state.setdefault(int(pid), {})[key] = v
        elif k != "rng":
            rest[k] = v
    opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})
    gen.set_state(t["rng"])
    return rest, info


def check_meta(folder: str | os.PathLike, stored: Mapping, wanted: Mapping, keys, hint: str) -> None:
    """Refuse to resume when any of ``keys`` differs between the stored run and this one."""
    for key in keys:
        if stored.get(key) != wanted.get(key):
            raise RunStateError(
                f"{folder}: the stored run was started with a different {key} "
                f"({stored.get(key)!r} != {wanted.get(key)!r}); {hint}"
            )


def has_run_state(folder: str | os.PathLike, name: str) -> bool:
    folder = Path(folder)
    return (folder / f"{name}.json").is_file() and (folder / f"{name}.safetensors").is_file()
