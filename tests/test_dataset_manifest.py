"""The dataset manifest: a rebuilt dataset is checked against it, and a difference is located."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from conftest import load_script

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "libero10_tiny"


def _script():
    return load_script("dataset_manifest")


def test_manifest_verifies_a_copy_and_locates_a_change(tmp_path, capsys):
    mod = _script()
    data = tmp_path / "data"
    shutil.copytree(TINY, data)
    man = tmp_path / "m.json"
    assert mod.main([str(data), str(man)]) == 0
    m = json.loads(man.read_text())
    assert len(m["episodes"]) == 3 and all(len(e["arrays_sha256"]) == 64 for e in m["episodes"])
    assert m["collection"]["command"].startswith("python -m mapvla.data.collect")
    assert mod.main([str(data), str(man), "--verify"]) == 0
    # one changed byte in one data file: the file is named, the run fails
    f = next(p for p in sorted(data.rglob("*.parquet")) if "mapvla" not in p.parts)
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0xFF
    f.write_bytes(bytes(b))
    capsys.readouterr()
    assert mod.main([str(data), str(man), "--verify"]) == 1
    out = capsys.readouterr().out
    assert str(f.relative_to(data)) in out
    # where each side was collected, to tell a CPU or software drift from a changed collection
    assert "manifest: collected on " in out and "folder: collected on " in out and "software unrecorded" in out
    # a changed file that holds no episode array: the episodes still match, and the verdict says so
    info = data / "meta" / "info.json"
    f.write_bytes(bytes(b[: len(b) // 2] + bytes([b[len(b) // 2] ^ 0xFF]) + b[len(b) // 2 + 1 :]))  # undo
    capsys.readouterr()
    assert mod.main([str(data), str(man), "--verify"]) == 0
    info.write_text(info.read_text() + "\n")
    assert mod.main([str(data), str(man), "--verify"]) == 1
    out = capsys.readouterr().out
    assert "file meta/info.json: differs" in out and "every episode's arrays" in out
