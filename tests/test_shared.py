"""The bottom layer: atomic writes, JSON encoding, run state, and the rule that it imports nothing above it."""

from __future__ import annotations

import ast
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from mapvla.shared import io
from mapvla.shared.train_state import RunStateError, check_meta, has_run_state, load_run_state, save_run_state

SHARED = Path(__file__).resolve().parents[1] / "src" / "mapvla" / "shared"


def test_shared_imports_nothing_above_it():
    for f in SHARED.glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for n in names:
                assert not n.startswith("mapvla.") or n.startswith("mapvla.shared"), f"{f.name} imports {n}"


def test_json_default_encodes_numpy_and_refuses_the_unknown():
    obj = {"a": np.arange(3), "b": np.float32(1.5), "c": (1, 2), "d": np.int64(4), "e": np.bool_(True)}
    assert json.loads(io.dumps(obj)) == {"a": [0, 1, 2], "b": 1.5, "c": [1, 2], "d": 4, "e": True}
    with pytest.raises(TypeError, match="object"):
        io.dumps({"x": object()})


def test_write_json_replaces_atomically_and_leaves_no_tmp(tmp_path):
    p = tmp_path / "sub" / "x.json"
    io.write_json(p, {"v": 1})
    io.write_json(p, {"v": 2})
    assert json.loads(p.read_text()) == {"v": 2}
    assert not io.tmp_path(p).exists()


def test_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "x.json"
    io.write_json(p, {"v": 1})
    with pytest.raises(TypeError):
        io.write_json(p, {"v": object()})
    assert json.loads(p.read_text()) == {"v": 1}


def test_save_tensors_numpy_and_torch(tmp_path):
    from safetensors.numpy import load_file as load_np
    from safetensors.torch import load_file as load_t

    io.save_tensors(tmp_path / "a.safetensors", {"x": np.arange(6, dtype=np.float32).reshape(2, 3)})
    np.testing.assert_array_equal(load_np(str(tmp_path / "a.safetensors"))["x"], np.arange(6).reshape(2, 3))
    io.save_tensors(tmp_path / "b.safetensors", {"y": torch.ones(2)}, commit_now=False)
    assert not (tmp_path / "b.safetensors").exists()
    io.commit([tmp_path / "b.safetensors"])
    assert torch.equal(load_t(str(tmp_path / "b.safetensors"))["y"], torch.ones(2))


def test_append_jsonl_flushes_each_record(tmp_path):
    p = tmp_path / "log.jsonl"
    with open(p, "a", encoding="utf-8") as f:
        io.append_jsonl(f, {"i": 1})
        assert p.read_text().splitlines() == ['{"i": 1}']  # on disk before the file is closed
        io.append_jsonl(f, {"i": np.int32(2)})
    assert [json.loads(x)["i"] for x in p.read_text().splitlines()] == [1, 2]


def test_run_state_round_trip_restores_optimizer_and_rng(tmp_path):
    torch.manual_seed(0)
    w = torch.nn.Parameter(torch.randn(4))
    opt = torch.optim.AdamW([w], lr=0.1)
    gen = torch.Generator().manual_seed(3)
    for _ in range(3):
        opt.zero_grad()
        (w**2).sum().backward()
        opt.step()
    torch.randn(2, generator=gen)
    assert not has_run_state(tmp_path, "s")
    save_run_state(tmp_path, "s", {"w": w.detach()}, opt, gen, {"step": 3, "hash": "h"})
    assert has_run_state(tmp_path, "s")
    expected_next = torch.randn(5, generator=gen)

    w2 = torch.nn.Parameter(torch.zeros(4))
    opt2 = torch.optim.AdamW([w2], lr=0.1)
    gen2 = torch.Generator().manual_seed(99)
    tensors, info = load_run_state(tmp_path, "s", opt2, gen2)
    assert info["step"] == 3 and torch.equal(tensors["w"], w.detach())
    assert torch.equal(torch.randn(5, generator=gen2), expected_next)
    a, b = opt.state_dict()["state"][0], opt2.state_dict()["state"][0]
    assert torch.equal(a["exp_avg"], b["exp_avg"]) and torch.equal(a["exp_avg_sq"], b["exp_avg_sq"])
    check_meta(tmp_path, info, {"hash": "h"}, ["hash"], "use another folder")
    with pytest.raises(RunStateError, match="different hash .*use another folder"):
        check_meta(tmp_path, info, {"hash": "other"}, ["hash"], "use another folder")


def test_software_versions_name_the_installed_builds_without_importing_them():
    import importlib.metadata
    import sys

    from mapvla.shared.provenance import SOFTWARE, software_versions

    was_imported = "robosuite" in sys.modules
    v = software_versions()
    assert set(v) == {"python", *SOFTWARE}
    assert v["numpy"] == np.__version__ and v["torch"] == torch.__version__
    assert v["mujoco"] == importlib.metadata.version("mujoco")
    assert ("robosuite" in sys.modules) == was_imported  # read from metadata, nothing imported


def _cpuinfo(**fields):
    block = "\n".join(f"{k.replace('_', ' ')}\t: {v}" for k, v in fields.items())
    return f"{block}\n\n{block}\n"  # two processors, as /proc/cpuinfo lists them


def test_cpu_description_tells_apart_generations_that_share_a_model_name():
    from mapvla.shared.provenance import cpu_description

    # a hypervisor reports "AMD EPYC" for both: family, model and the vector ISA differ (and so does rounding)
    zen3 = _cpuinfo(
        processor=0,
        vendor_id="AuthenticAMD",
        cpu_family=25,
        model=1,
        model_name="AMD EPYC",
        stepping=1,
        flags="fpu sse4_2 avx avx2 fma",
    )
    zen5 = _cpuinfo(
        processor=0,
        vendor_id="AuthenticAMD",
        cpu_family=26,
        model=2,
        model_name="AMD EPYC",
        stepping=1,
        flags="fpu sse4_2 avx avx2 avx512f avx512_bf16",
    )
    assert cpu_description(zen3) == "AMD EPYC (family 25, model 1, stepping 1, AVX2)"
    assert cpu_description(zen5) == "AMD EPYC (family 26, model 2, stepping 1, AVX-512)"
    # only the first processor's block is read
    assert cpu_description(zen5 + "\nprocessor\t: 1\nmodel name\t: other\n") == cpu_description(zen5)
    arm = "processor\t: 0\nFeatures\t: fp asimd evtstrm\nCPU implementer\t: 0x41\n"
    assert cpu_description(arm) == "NEON"
    assert cpu_description("") == ""


def test_machine_description_names_this_cpu_generation():
    import platform

    from mapvla.shared.provenance import cpu_description, machine_description

    desc = machine_description()
    if platform.system() == "Linux":
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = cpu_description(f.read())
        assert desc.startswith(cpu + ", ") and f"{os.cpu_count()} cores" in desc
