"""How to compute on this machine: the ComputePlan, where it comes from and how it is applied.

Presets (nerf/config.py) name WHAT to model; a ComputePlan says HOW to compute it here:
- ``mlp_bf16``: the MLP heads ("density", "color") that run under CPU bf16 autocast. bf16 GEMMs
  are fast only where the CPU has native bf16 (AVX512_BF16 / AMX); on an AVX2-only CPU a bf16
  Linear stack is about 5x slower than float32;
- ``threads``: torch's intra-op threads (0 = torch's default, all usable cores; 1 = one: on a
  loaded 2-core machine OpenMP joins wait on preempted threads);
- ``render_chunk``: rays per no-grad render call (cache-sized chunks beat big ones on a CPU);
- ``kernels``: "fast" or "reference" (nerf/kernels.py).

``plan_for(model_cfg, device)`` is what every stage that trains or renders calls: on a CPU the
plan is measured once per machine and workload (nerf/calibrate.py, a few seconds on a tiny
synthetic batch) and cached in ``cache_path()`` (``$CLOUDSTUDIO_CACHE_DIR``, else
``$XDG_CACHE_HOME/cloudstudio``, else ``~/.cache/cloudstudio``: compute-plans.json) under a key
made of the machine's fingerprint (CPU model, flags, torch version and capability, ISA limits:
nerf/machine.py), the kernels' source hash, the workload's shape and the load class
(``load_class``: a busy and a quiet machine each get their own plan); a new CPU, torch or
kernel source calibrates afresh, and ``recalibrate=True`` (``--calibrate``) always does. A
CUDA device needs no CPU plan: it gets ``fixed_plan``. ``CLOUDSTUDIO_COMPUTE=fixed`` turns the
calibration off (the test suite does, for reproducible numerics): the plan is then
``fixed_plan(cfg)``, what the config itself says (its ``field.mlp_bf16``, its
``eval_num_rays_per_chunk``, torch's threads, fast kernels).

``apply_plan(plan, model)``: threads and kernel mode for the process, bf16 heads and render
chunk for the model. A plan is saved nowhere in the model: a checkpoint trained on one machine
renders with the plan of the machine that loads it.

Thread affinity: call from the thread that starts the work, before it starts (threads and the
kernel mode are process-wide).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from cloudstudio.nerf.config import MLP_BF16_HEADS, NerfactoConfig

_log = logging.getLogger(__name__)
CACHE_NAME = "compute-plans.json"
CACHE_VERSION = 1
MAX_CACHE_ENTRIES = 64


@dataclass(frozen=True)
class ComputePlan:
    mlp_bf16: tuple[str, ...] = ()
    threads: int = 0
    render_chunk: int = 1024
    kernels: Literal["fast", "reference"] = "fast"

    def __post_init__(self) -> None:
        unknown = sorted(set(self.mlp_bf16) - set(MLP_BF16_HEADS))
        if unknown:
            raise ValueError(f"mlp_bf16 names unknown MLP heads {unknown}; use some of {MLP_BF16_HEADS}")
        if self.threads < 0 or self.render_chunk < 1 or self.kernels not in ("fast", "reference"):
            raise ValueError(f"invalid compute plan {self}")

    def to_dict(self) -> dict:
        return {"mlp_bf16": list(self.mlp_bf16), "threads": self.threads, "render_chunk": self.render_chunk,
                "kernels": self.kernels}

    @classmethod
    def from_dict(cls, d: dict) -> ComputePlan:
        return cls(tuple(d["mlp_bf16"]), int(d["threads"]), int(d["render_chunk"]), str(d["kernels"]))

    def describe(self) -> str:
        bf16 = "+".join(self.mlp_bf16) if self.mlp_bf16 else "none"
        threads = "all cores" if self.threads == 0 else str(self.threads)
        return f"bf16 heads {bf16}, threads {threads}, render chunk {self.render_chunk}, {self.kernels} kernels"


def fixed_plan(cfg: NerfactoConfig) -> ComputePlan:
    """The plan the config itself implies (no measurement)."""
    return ComputePlan(tuple(cfg.field.mlp_bf16), 0, int(cfg.eval_num_rays_per_chunk), "fast")


def apply_plan(plan: ComputePlan, model=None, process: bool = True) -> None:
    """Threads and kernel mode for this process (``process``: a training or batch process, not
    the editor's window, whose own threads are tuned for the GUI); bf16 heads and render chunk
    for ``model`` (a NerfactoModel, whose resolved config is its own copy: the saved training
    config is untouched)."""
    if model is not None:
        model.field.set_bf16_heads(plan.mlp_bf16)
        model.cfg.eval_num_rays_per_chunk = plan.render_chunk
    if not process:
        return
    import torch

    from cloudstudio.nerf import kernels

    if plan.threads > 0 and torch.get_num_threads() != plan.threads:
        torch.set_num_threads(plan.threads)
    elif plan.threads == 0:
        from cloudstudio.nerf.machine import usable_cores
        if torch.get_num_threads() != usable_cores():
            torch.set_num_threads(usable_cores())
    kernels.set_mode(plan.kernels)


# ------------------------------------------------------------------------------ the cache
def cache_path() -> Path:
    root = os.environ.get("CLOUDSTUDIO_CACHE_DIR")
    if root:
        return Path(root) / CACHE_NAME
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "cloudstudio" / CACHE_NAME


def workload(cfg: NerfactoConfig) -> dict:
    """The shape of the work a plan was measured on (what its speed depends on)."""
    s, f = cfg.sampler, cfg.field
    return {"rays": cfg.train_num_rays_per_batch, "proposal_samples": list(s.num_proposal_samples_per_ray),
            "samples": s.num_nerf_samples_per_ray, "hidden": [f.hidden_dim, f.hidden_dim_color],
            "layers": [f.num_layers, f.num_layers_color], "table": f.grid.log2_hashmap_size,
            "levels": f.grid.num_levels}


BUSY_LOAD_PER_CORE = 0.75  # 1-minute load at or above this times the cores: a "busy" machine


def load_class(info: dict) -> str:
    """"busy" or "quiet": whether other work already keeps the cores occupied. The best thread
    count differs between the two (on a busy 2-core machine OpenMP joins wait on preempted
    threads), so each has its own plan, measured the first time the machine is in that state."""
    load = info.get("load")
    if not load:
        return "quiet"
    return "busy" if load[0] >= BUSY_LOAD_PER_CORE * max(1, int(info.get("cores") or 1)) else "quiet"


def cache_key(cfg: NerfactoConfig, info: dict | None = None) -> str:
    from cloudstudio.nerf import hashgrid_cpp
    from cloudstudio.nerf.machine import describe, fingerprint

    info = info or describe()
    try:
        kernels_hash = hashgrid_cpp.source_hash()
    except OSError:
        kernels_hash = "missing"
    return fingerprint(info, {"workload": workload(cfg), "kernels": kernels_hash, "v": CACHE_VERSION,
                              "load": load_class(info)})


def read_cache() -> dict:
    """The cache's entries {key: entry}; an unreadable or foreign file counts as empty (it is
    rewritten on the next calibration), never an error."""
    try:
        doc = json.loads(cache_path().read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(doc, dict) or doc.get("version") != CACHE_VERSION or not isinstance(doc.get("entries"), dict):
        return {}
    return doc["entries"]


def cached_entry(cfg: NerfactoConfig, info: dict | None = None) -> dict | None:
    entry = read_cache().get(cache_key(cfg, info))
    if not isinstance(entry, dict):
        return None
    try:
        ComputePlan.from_dict(entry["plan"])
    except (KeyError, TypeError, ValueError):
        return None
    return entry


def store(cfg: NerfactoConfig, entry: dict, info: dict | None = None) -> Path | None:
    """Add ``entry`` to the cache (atomically); None when the cache folder cannot be written (a
    read-only home: the plan still applies to this run, it is just measured again next time)."""
    from cloudstudio.io.atomic import atomic_write_json

    entries = read_cache()
    entries[cache_key(cfg, info)] = entry
    if len(entries) > MAX_CACHE_ENTRIES:  # oldest first out
        for k in sorted(entries, key=lambda k: entries[k].get("created", 0))[:len(entries) - MAX_CACHE_ENTRIES]:
            del entries[k]
    path = cache_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, {"version": CACHE_VERSION, "entries": entries})
    except OSError as exc:
        _log.warning("could not write the compute-plan cache %s (%s); it will be measured again next time",
                     path, exc)
        return None
    return path


# ------------------------------------------------------------------------------ the entry point
def calibration_enabled() -> bool:
    return os.environ.get("CLOUDSTUDIO_COMPUTE", "auto").strip().lower() != "fixed"


def plan_for(cfg: NerfactoConfig, device: str = "auto", recalibrate: bool = False,
             report=None, measure: bool = True) -> ComputePlan:
    """The plan to train / render ``cfg`` with on ``device`` (module docstring). ``report(text)``
    (default: the log) hears what was chosen and why. ``measure`` False (a render in the
    editor's window process, which must not spend seconds timing): a cached plan, else float32
    heads with the config's chunk (safe on every CPU; never the config's bf16 heads)."""
    from cloudstudio.nerf.trainer import resolve_device

    say = report or _log.info
    if resolve_device(device).type != "cpu":
        return fixed_plan(cfg)
    if not calibration_enabled() and not recalibrate:
        return fixed_plan(cfg)
    from cloudstudio.nerf.machine import describe
    info = describe()
    entry = None if recalibrate else cached_entry(cfg, info)
    if entry is not None:
        plan = ComputePlan.from_dict(entry["plan"])
        say(f"Compute plan (measured on this machine {time.strftime('%Y-%m-%d', time.localtime(entry['created']))}, "
            f"{load_class(info)}): {plan.describe()}")
        return plan
    if not measure:
        return ComputePlan((), 0, int(cfg.eval_num_rays_per_chunk), "fast")
    from cloudstudio.nerf.calibrate import calibrate
    result = calibrate(cfg)
    entry = {"plan": result.plan.to_dict(), "created": time.time(), "seconds": result.seconds,
             "timings_ms": result.timings_ms, "why": result.why, "machine": info,
             "workload": workload(cfg), "load_class": load_class(info)}
    where = store(cfg, entry, info)
    say(f"Calibrated this machine ({load_class(info)}) in {result.seconds:.1f} s: {result.plan.describe()} "
        f"({'; '.join(result.why)})"
        + (f"; cached in {where}" if where else ""))
    return result.plan


def plan_dict(plan: ComputePlan) -> dict:
    return dataclasses.asdict(plan)
