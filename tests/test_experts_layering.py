"""Import layering: the experts sit above the simulators and the data formats, never below them.

Checked on the source files' import statements (parsed with ``ast``, so an import inside a function counts
too), not by importing anything."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Absolute names of the modules a source file imports (relative imports resolved against ``module``);
    ``from a import b`` yields ``a`` and ``a.b`` (``b`` may be a submodule)."""
    package = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.add(name)
            found.update(f"{name}.{alias.name}" for alias in node.names)
    return found


def imports_of(package: str) -> dict[str, set[str]]:
    root = SRC.joinpath(*package.split("."))
    out = {}
    for path in sorted(root.rglob("*.py")):
        out[module_name(path)] = imported_modules(
            path.read_text(encoding="utf-8"), module_name(path), path.name == "__init__.py"
        )
    return out


def reaches(name: str, target: str) -> bool:
    return name == target or name.startswith(target + ".")


@pytest.mark.parametrize("lower", ["mapvla.envs", "mapvla.data"])
def test_envs_and_data_never_import_the_experts(lower):
    modules = imports_of(lower)
    assert modules, f"no source files found under {lower}"
    offenders = {m: sorted(i for i in names if reaches(i, "mapvla.experts")) for m, names in modules.items()}
    assert not {m: i for m, i in offenders.items() if i}


def test_the_old_expert_package_under_envs_is_gone():
    assert not (SRC / "mapvla" / "envs" / "libero" / "experts").exists()


def test_geometry_needs_no_simulator():
    path = SRC / "mapvla" / "experts" / "geometry.py"
    names = imported_modules(path.read_text(encoding="utf-8"), "mapvla.experts.geometry")
    assert {n.split(".")[0] for n in names} <= {"__future__", "numpy"}


@pytest.mark.parametrize(
    "source, module, hit",
    [
        ("from mapvla.experts import get_expert", "mapvla.data.collect2", True),
        ("import mapvla.experts.registry as r", "mapvla.envs.libero.env", True),
        ("def f():\n    from ...experts.record import run_expert", "mapvla.envs.libero.env", True),
        ("from .. import experts", "mapvla.data.lerobot.reader", False),  # resolves to mapvla.data.experts
        ("from ... import experts", "mapvla.data.lerobot.reader", True),
        ("from mapvla.envs.libero.env import LiberoEnv", "mapvla.data.x", False),
        ("import mapvla.expertsystem", "mapvla.data.x", False),
    ],
)
def test_the_check_sees_every_form_of_import(source, module, hit):
    names = imported_modules(source, module)
    assert any(reaches(n, "mapvla.experts") for n in names) == hit
