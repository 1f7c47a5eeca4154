"""`cloudstudio doctor`: this machine, the compute plan chosen for it and the speeds it measured.

Prints the CPU (model, the flags that decide which kernels are fast, cores, load), torch (version,
the capability its CPU dispatch chose, ISA limits from the environment), whether the C++ kernels
load, and, per preset, the cached compute plan (nerf/compute.py) with the step times of every
variant the calibration timed. ``--calibrate`` measures again first; ``--json`` prints the same as
JSON. Argparse and printing only: the work is nerf.machine, nerf.compute and nerf.calibrate.
"""

from __future__ import annotations

import argparse
import json
import time


def add_parsers(sub) -> None:
    from cloudstudio.nerf.config import PRESET_NAMES

    p = sub.add_parser("doctor", help="this machine, its compute plan and measured speeds",
                       description="Show what this machine is (CPU, instruction sets, torch), how cloudstudio "
                       "chose to compute on it (bf16 MLP heads, threads, render chunk, kernels) and the "
                       "speeds that choice was measured from.")
    p.add_argument("--preset", choices=PRESET_NAMES, action="append", default=None,
                   help="presets to show (default cpu-fast; repeat for more)")
    p.add_argument("--calibrate", action="store_true", help="measure the compute plan again first (a few seconds)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=cmd_doctor)


def _report(presets: list[str], calibrate: bool) -> dict:
    from cloudstudio.nerf import hashgrid_cpp
    from cloudstudio.nerf.compute import cache_path, cached_entry, calibration_enabled, plan_for
    from cloudstudio.nerf.config import preset
    from cloudstudio.nerf.machine import describe

    info = describe()
    ext = hashgrid_cpp.load_extension()
    doc = {"machine": info, "kernels": {"loaded": ext is not None, "error": hashgrid_cpp.load_error()},
           "cache": str(cache_path()), "calibration": "on" if calibration_enabled() else "off (CLOUDSTUDIO_COMPUTE=fixed)",
           "presets": {}}
    for name in presets:
        cfg = preset(name)
        if calibrate:
            plan_for(cfg, "cpu", recalibrate=True, report=lambda text: None)
        entry = cached_entry(cfg, info)
        doc["presets"][name] = entry if entry is not None else {"plan": None}
    return doc


def cmd_doctor(args: argparse.Namespace) -> int:
    doc = _report(args.preset or ["cpu-fast"], args.calibrate)
    if args.json:
        print(json.dumps(doc, indent=2, default=str))
        return 0
    m = doc["machine"]
    flags = ", ".join(f for f, on in m["cpu_flags"].items() if on) or "none of the tracked ones"
    print(f"CPU:     {m['cpu_model']} ({m['machine']}), {m['cores']} usable cores, load {m['load']}")
    print(f"Flags:   {flags}")
    limits = ", ".join(f"{k}={v}" for k, v in m["isa_limits"].items()) or "none"
    print(f"torch:   {m['torch']}, CPU capability {m['torch_capability']}, {m['torch_threads']} threads, "
          f"CUDA {'yes' if m['cuda'] else 'no'}; ISA limits: {limits}")
    k = doc["kernels"]
    print(f"Kernels: {'C++ hash grid and ray kernels loaded' if k['loaded'] else 'not available: ' + str(k['error'])}")
    print(f"Plans:   {doc['cache']} (calibration {doc['calibration']})")
    from cloudstudio.nerf.compute import ComputePlan
    for name, entry in doc["presets"].items():
        if entry.get("plan") is None:
            print(f"  {name}: not measured on this machine yet (the first training measures it; "
                  f"`cloudstudio doctor --calibrate --preset {name}` does it now)")
            continue
        plan = ComputePlan.from_dict(entry["plan"])
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(entry["created"]))
        print(f"  {name}: {plan.describe()}  (measured {when} in {entry['seconds']:.1f} s)")
        for variant, ms in entry["timings_ms"].items():
            print(f"      {variant:<18} {ms:8.1f} ms per training step")
        for reason in entry.get("why", []):
            print(f"      - {reason}")
    return 0
