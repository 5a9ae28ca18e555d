"""The layers import downward only: a check on the source files' import statements (parsed, not executed)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "mapvla"

# package -> packages it must never import (directly, at module level or inside functions)
FORBIDDEN = {
    "shared": ("mapvla.",),  # the bottom layer: nothing of mapvla but itself
    "offline": ("mapvla.online", "mapvla.eval", "mapvla.experiments", "mapvla.serving"),
    "online": (
        "mapvla.eval",
        "mapvla.experiments",
        "mapvla.serving",
        "mapvla.offline.segmentation",
        "mapvla.offline.alignment",
        "mapvla.offline.task_segmentation",
        "mapvla.offline.tuning",
        "mapvla.offline.build",
    ),
    "envs": ("mapvla.data", "mapvla.policies", "mapvla.offline", "mapvla.online", "mapvla.eval"),
    # demonstrations know no policy: a policy hands the loaders its frame transform (VLAPolicy.frame_transform)
    "data": (
        "mapvla.policies",
        "mapvla.offline",
        "mapvla.online",
        "mapvla.eval",
        "mapvla.experiments",
        "mapvla.serving",
        "mapvla.envs",
        "mapvla.experts",
    ),
    "policies": ("mapvla.offline", "mapvla.online", "mapvla.eval", "mapvla.experiments", "mapvla.serving"),
}


def imports_of(path: Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
    return out


def violations(package: str, forbidden: tuple[str, ...], src: Path = SRC) -> list[str]:
    bad = []
    for f in sorted((src / package).rglob("*.py")):
        for name in imports_of(f):
            if package == "shared" and name.startswith("mapvla.shared"):
                continue
            if any(
                name == p.rstrip(".") or name.startswith(p if p.endswith(".") else p + ".") or name == p
                for p in forbidden
            ):
                bad.append(f"{f.relative_to(src)} imports {name}")
    return bad


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_upward_imports(package):
    assert violations(package, FORBIDDEN[package]) == []


def test_the_check_sees_a_violation(tmp_path):
    # the rule must be able to fail: a fake package importing upward is reported
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "x.py").write_text("def f():\n    from mapvla.online import retrieve\n")
    assert violations("shared", ("mapvla.",), tmp_path) == ["shared/x.py imports mapvla.online"]
