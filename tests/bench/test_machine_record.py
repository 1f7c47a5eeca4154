"""Every bench JSON records the machine (bench/machine_record.py, nerf/machine.py)."""

from __future__ import annotations

import json

from cloudstudio.bench.machine_record import START_LOAD, with_machine


def test_the_record_names_cpu_flags_torch_threads_and_load() -> None:
    rec = with_machine({"figure": 1.0})
    m = json.loads(json.dumps(rec))["machine"]
    assert rec["figure"] == 1.0 and m["cpu_model"] and m["cores"] >= 1 and m["torch_threads"] >= 1
    assert set(m["cpu_flags"]) >= {"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"}
    assert m["torch_capability"] and m["torch"].startswith("2.")
    assert m["load_before"] == START_LOAD and len(m["load_after"]) == 3
    assert with_machine({}, load_before=[9.0, 9.0, 9.0])["machine"]["load_before"] == [9.0, 9.0, 9.0]


def test_isa_limits_are_recorded(monkeypatch) -> None:
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert with_machine({})["machine"]["isa_limits"] == {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
