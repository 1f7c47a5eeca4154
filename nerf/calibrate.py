"""Per-machine calibration: time the ways of computing one workload, pick the fastest.

Why measure instead of deciding from CPU flags: the same flag set behaves differently under
load, with other torch builds and ISA limits (a bf16 colour head was +7 % on an AMX machine
and about 5x slower on AVX2-only CPUs; one torch thread beats two on a loaded 2-core machine
and loses on an idle one). A few seconds of timing on the user's machine settles it.

``calibrate(cfg, budget_s)`` builds a NerfactoModel of ``cfg`` (fresh weights; its cost per
step does not depend on what it has learnt: nerfacto's sample counts are fixed) and a synthetic
batch of ``cfg.train_num_rays_per_batch`` random rays, then times, in interleaved rounds (each
round runs every variant once, so load changes hit all of them alike; the first round is a
warm-up and is dropped), one training forward + backward per variant:
  ``float32`` (the base: no bf16 head, torch's threads, fast kernels), ``bf16:color``,
  ``bf16:density``, ``threads:1``, ``kernels:reference``;
a variant whose first timing is over 3x the base's, or whose first two are both over 1.5x, is
timed no more; a
variant replaces the base's choice only when its median is at least ``margin`` (5 %) faster
(bf16 heads also cost accuracy: they must earn their place). The combination is then timed
against the base in two more rounds, and dropped for the base if it is not faster. Last, the
no-grad render chunk: ``render_in_chunks`` of 4096 rays in chunks of CHUNKS, fastest median.

Returns a Calibration: the ComputePlan, the median milliseconds of every variant, the reasons
and the seconds it took (the C++ extension's one-off build, if it happens here, is not
counted: it is needed for training anyway, and ``build_seconds`` says how long it took).
Thread affinity: the caller's thread; it changes torch's thread count and the kernel mode while
it runs and restores both.
"""

from __future__ import annotations

import copy
import statistics
import time
from dataclasses import dataclass, field

import torch

from cloudstudio.nerf import kernels
from cloudstudio.nerf.compute import ComputePlan
from cloudstudio.nerf.config import NerfactoConfig

CHUNKS = (1024, 4096)
RENDER_RAYS = 4096
MARGIN = 0.05
SLOW = 1.5  # a variant whose fastest time is this many times the base's is timed no more


@dataclass
class Calibration:
    plan: ComputePlan
    timings_ms: dict[str, float]
    why: list[str]
    seconds: float
    rounds: int
    build_seconds: float | None = None
    base_ms: float = 0.0
    chosen_ms: float = 0.0
    chunk_ms: dict[str, float] = field(default_factory=dict)


def _variants(threads_all: int) -> dict[str, ComputePlan]:
    return {"float32": ComputePlan(threads=threads_all),
            "bf16:color": ComputePlan(("color",), threads_all),
            "bf16:density": ComputePlan(("density",), threads_all),
            "threads:1": ComputePlan(threads=1),
            "kernels:reference": ComputePlan(threads=threads_all, kernels="reference")}


class _Bench:
    """A model and a synthetic batch, timed under one plan at a time."""

    def __init__(self, cfg: NerfactoConfig, seed: int = 0) -> None:
        from cloudstudio.nerf.model import NerfactoModel

        cfg = copy.deepcopy(cfg)
        cfg.field.mlp_bf16 = ()
        self.gen = torch.Generator().manual_seed(seed)
        torch_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        self.model = NerfactoModel(cfg, num_images=4)
        torch.random.set_rng_state(torch_state)  # the caller's RNG stream is not disturbed
        n = cfg.train_num_rays_per_batch
        self.origins = torch.rand(n, 3, generator=self.gen) * 0.4 - 0.2
        d = torch.randn(n, 3, generator=self.gen)
        self.directions = d / d.norm(dim=-1, keepdim=True)
        self.cams = torch.randint(0, 4, (n,), generator=self.gen)
        self.rgb = torch.rand(n, 3, generator=self.gen)
        m = RENDER_RAYS
        o = torch.rand(m, 3, generator=self.gen) * 0.4 - 0.2
        dr = torch.randn(m, 3, generator=self.gen)
        self.render_rays = self.model.make_rays(o, dr / dr.norm(dim=-1, keepdim=True), None)

    def use(self, plan: ComputePlan) -> None:
        from cloudstudio.nerf.compute import apply_plan
        apply_plan(plan, self.model)

    def step_seconds(self) -> float:
        self.model.train()
        t0 = time.perf_counter()
        rays = self.model.make_rays(self.origins, self.directions, self.cams)
        out = self.model(rays, generator=self.gen)
        self.model.losses(out, self.rgb).total.backward()
        dt = time.perf_counter() - t0
        self.model.zero_grad(set_to_none=True)
        return dt

    def render_seconds(self, chunk: int) -> float:
        from cloudstudio.nerf.model import render_in_chunks
        t0 = time.perf_counter()
        render_in_chunks(self.model, self.render_rays, chunk)
        return time.perf_counter() - t0


def _median_ms(xs: list[float]) -> float:
    return round(1000 * statistics.median(xs), 3)


def choose_plan(med: dict[str, float], cores: int, margin: float = MARGIN) -> tuple[ComputePlan, list[str]]:
    """The plan from the variants' median ms (keys as ``_variants``; a missing one was not
    timed) and the reasons: each variant that beats "float32" by ``margin`` adds its change.
    Render chunk 1024 (measured separately)."""
    base = med["float32"]
    why, heads = [], []
    for head in ("color", "density"):
        ms = med.get(f"bf16:{head}")
        if ms is not None and ms <= base * (1 - margin):
            heads.append(head)
            why.append(f"bf16 {head} head {ms:.1f} ms vs float32 {base:.1f} ms")
    threads = 0
    if med.get("threads:1") is not None and med["threads:1"] <= base * (1 - margin):
        threads = 1
        why.append(f"1 thread {med['threads:1']:.1f} ms vs {cores} threads {base:.1f} ms")
    mode = "fast"
    if med.get("kernels:reference") is not None and med["kernels:reference"] <= base * (1 - margin):
        mode = "reference"
        why.append(f"reference kernels {med['kernels:reference']:.1f} ms vs fast {base:.1f} ms")
    return ComputePlan(tuple(heads), threads, 1024, mode), why


def calibrate(cfg: NerfactoConfig, budget_s: float = 8.0, min_rounds: int = 3, max_rounds: int = 8,
              margin: float = MARGIN) -> Calibration:
    """Measure and choose (module docstring). ``budget_s`` bounds the timing rounds (at least
    ``min_rounds`` are run whatever it says)."""
    from cloudstudio.nerf import hashgrid_cpp
    from cloudstudio.nerf.machine import usable_cores

    hashgrid_cpp.load_extension()  # a first build is not part of the calibration's time
    build = hashgrid_cpp.load_seconds()
    old_threads, old_mode = torch.get_num_threads(), kernels.mode()
    start = time.perf_counter()
    try:
        return _calibrate(cfg, budget_s, min_rounds, max_rounds, margin, usable_cores(), start, build)
    finally:
        torch.set_num_threads(old_threads)
        kernels.set_mode(old_mode)


def _calibrate(cfg, budget_s, min_rounds, max_rounds, margin, cores, start, build) -> Calibration:
    bench = _Bench(cfg)
    variants = _variants(0)
    if cores <= 1:
        del variants["threads:1"]
    times: dict[str, list[float]] = {k: [] for k in variants}
    rounds = 0
    step_budget = 0.7 * budget_s
    dropped: set[str] = set()
    while rounds < max_rounds and (rounds < min_rounds + 1 or time.perf_counter() - start < step_budget):
        for name, plan in variants.items():
            if name in dropped:
                continue
            bench.use(plan)
            dt = bench.step_seconds()
            if rounds > 0:  # round 0 warms every variant up
                times[name].append(dt)
        rounds += 1
        if rounds >= 2:  # a variant far slower than the base needs no more timing
            base_now = statistics.median(times["float32"])
            limit = (2 * SLOW if rounds == 2 else SLOW) * base_now  # one sample: a wider margin
            dropped |= {k for k, v in times.items() if k != "float32" and min(v) > limit}
    med = {k: _median_ms(v) for k, v in times.items()}
    base = med["float32"]
    chosen, why = choose_plan(med, cores, margin)
    chosen_ms = base
    if chosen != variants["float32"]:
        pair = {"chosen": [], "float32": []}
        for _ in range(2):
            for name, plan in (("chosen", chosen), ("float32", variants["float32"])):
                bench.use(plan)
                pair[name].append(bench.step_seconds())
        chosen_ms, base_again = _median_ms(pair["chosen"]), _median_ms(pair["float32"])
        if chosen_ms >= base_again:
            why.append(f"the combination ({chosen_ms:.1f} ms) was not faster than float32 ({base_again:.1f} ms) "
                       "in a second look: float32 kept")
            chosen, chosen_ms = variants["float32"], base_again
    if not why:
        why.append(f"float32, all {cores} threads and the fast kernels were fastest ({base:.1f} ms a step)")
    bench.use(chosen)
    chunk_times: dict[int, list[float]] = {c: [] for c in CHUNKS}
    for r in range(3):
        for c in CHUNKS:
            dt = bench.render_seconds(c)
            if r > 0:
                chunk_times[c].append(dt)
    chunk_ms = {str(c): _median_ms(v) for c, v in chunk_times.items()}
    best_chunk = min(CHUNKS, key=lambda c: statistics.median(chunk_times[c]))
    why.append(f"render chunk {best_chunk} ({chunk_ms[str(best_chunk)]:.0f} ms for {RENDER_RAYS} rays)")
    plan = ComputePlan(chosen.mlp_bf16, chosen.threads, best_chunk, chosen.kernels)
    return Calibration(plan, med, why, round(time.perf_counter() - start, 2), rounds - 1, build, base, chosen_ms,
                       chunk_ms)
