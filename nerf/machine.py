"""What machine this is, as far as the speed of training and rendering depends on it.

``describe()`` -> a JSON-ready dict: CPU model, the instruction-set flags that decide which
kernels are fast (avx2, avx512f, avx512_bf16, amx_bf16, amx_tile, ...), torch's version and the
capability its CPU dispatch chose (``torch.backends.cpu.get_cpu_capability()``: "AVX2",
"AVX512", ...), the ISA limits set in the environment (``ATEN_CPU_CAPABILITY``,
``ONEDNN_MAX_CPU_ISA``: they make a machine with AVX-512/AMX behave like an AVX2-only one), the
cores this process may use, torch's thread count and the load average. Every bench JSON records
it (bench/*.py) and the per-machine calibration (nerf/calibrate.py) keys its cache on
``fingerprint()``.

Linux reads /proc/cpuinfo and /proc/loadavg; elsewhere the fields say "unknown" (never raises).
Thread affinity: any thread.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from pathlib import Path

# flags that change which CPU kernels are fast (bf16 GEMMs are native only with avx512_bf16 / AMX)
FLAGS_THAT_MATTER = ("avx", "avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16",
                     "avx512_fp16", "amx_bf16", "amx_tile", "amx_int8")
ISA_ENV = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA")


def _cpuinfo() -> tuple[str, set[str]]:
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return platform.processor() or "unknown", set()
    model, flags = "unknown", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model == "unknown":
            model = value.strip()
        elif key in ("flags", "Features") and not flags:
            flags = set(value.split())
    return model, flags


def load_average() -> list[float] | None:
    """1, 5 and 15-minute load averages, None where the OS does not say."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (OSError, AttributeError):
        return None


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def torch_capability() -> str:
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # very old torch: no such query
        return "unknown"


def describe() -> dict:
    """The machine as a JSON-ready dict (module docstring)."""
    import torch

    model, flags = _cpuinfo()
    return {
        "cpu_model": model,
        "machine": platform.machine(),
        "cpu_flags": {f: f in flags for f in FLAGS_THAT_MATTER},
        "cores": usable_cores(),
        "torch": torch.__version__,
        "torch_capability": torch_capability(),
        "torch_threads": torch.get_num_threads(),
        "isa_limits": {k: os.environ[k] for k in ISA_ENV if k in os.environ},
        "cuda": torch.cuda.is_available(),
        "load": load_average(),
    }


def fingerprint(info: dict | None = None, extra: dict | None = None) -> str:
    """16 hex digits naming what the speed of a kernel depends on: CPU model and flags, cores,
    torch version and capability, ISA limits (not the load or the thread count), plus ``extra``."""
    info = info or describe()
    keep = {k: info[k] for k in ("cpu_model", "machine", "cpu_flags", "cores", "torch", "torch_capability",
                                 "isa_limits")}
    keep["extra"] = extra or {}
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:16]
