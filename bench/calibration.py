"""`cloudstudio bench calibration`: the per-machine calibration's time, and its choice against
the fixed choices it replaces, on the full instruction set and with AVX2 limits.

For each ``--isa`` (``native``: the machine as it is; ``avx2``: ``ATEN_CPU_CAPABILITY=avx2`` and
``ONEDNN_MAX_CPU_ISA=AVX2``, which make an AVX-512/AMX machine compute like an AVX2-only laptop)
a worker process (the limits act only when torch loads, hence one process per ISA):
1. runs the calibration (nerf/calibrate.py) ``--repeats`` times from scratch (no cache) and
   records its seconds and its choice each time;
2. builds one cpu-fast trainer on bench-room (80 training views, 320x240) and times training
   steps under three plans, in turns of 2 consecutive steps (the proposal networks step every
   other step this early, so 2-step turns give each plan both parities), the plans' order
   rotating every turn, ``--turns`` turns: ``calibrated`` (the first calibration's choice),
   ``preset`` (what cpu-fast fixed before calibration existed: a bf16 colour head, torch's
   threads, 1024-ray render chunks, fast kernels) and ``float32`` (no bf16 head at all);
3. renders one held-out view at 160x120 under each plan, 3 times interleaved.
Medians are reported, with the ratio calibrated : preset of step time and render time (below 1:
the calibration is faster). Every plan runs on the same model in the same minutes, so load
changes hit all three alike. The JSON holds both ISAs, each with its machine record.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

AVX2_ENV = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
PRESET_BEFORE = {"mlp_bf16": ["color"], "threads": 0, "render_chunk": 1024, "kernels": "fast"}
FLOAT32 = {"mlp_bf16": [], "threads": 0, "render_chunk": 1024, "kernels": "fast"}


def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("calibration", help="the per-machine calibration: its time and its choice "
                                    "against the fixed preset, full ISA and AVX2-limited",
                                    description=__doc__.split("\n\n")[0])
    p.add_argument("--isa", default="native,avx2", help="comma-separated: native, avx2 (default both)")
    p.add_argument("--preset", default="cpu-fast", choices=("cpu-fast", "nerfacto"))
    p.add_argument("--repeats", type=int, default=3, help="calibrations per ISA (default 3)")
    p.add_argument("--turns", type=int, default=20, help="2-step turns per plan (default 20)")
    p.add_argument("--json", required=True, help="write the results here")
    p.add_argument("--work", default=None, help="folder for the bench-room scene (kept; default a temp folder)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=main)


def main(args) -> int:
    if args.worker:
        return _worker(args)
    from cloudstudio.bench.nerf import synthetic_folder
    from cloudstudio.io.atomic import atomic_write_json
    from cloudstudio.io.errors import InputError

    isas = [s.strip() for s in args.isa.split(",") if s.strip()]
    bad = sorted(set(isas) - {"native", "avx2"})
    if bad or not isas:
        raise InputError(f"--isa {args.isa!r}: unknown {bad}.", "Use native, avx2 or native,avx2.")
    if args.repeats < 1 or args.turns < 1:
        raise InputError("--repeats and --turns must be at least 1.", "Pass positive numbers.")
    work = Path(args.work or tempfile.mkdtemp(prefix="bench-calibration-"))
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    synthetic_folder(work, "bench-room", {})  # rendered once, shared by the workers
    results = {}
    for isa in isas:
        out = work / f"worker-{isa}.json"
        env = dict(os.environ)
        for k in AVX2_ENV:
            env.pop(k, None)
        if isa == "avx2":
            env.update(AVX2_ENV)
        cmd = [sys.executable, "-m", "cloudstudio.cli", "bench", "calibration", "--worker", isa,
               "--preset", args.preset, "--repeats", str(args.repeats), "--turns", str(args.turns),
               "--json", str(out), "--work", str(work)]
        print(f"[{isa}] {' '.join(f'{k}={v}' for k, v in AVX2_ENV.items()) if isa == 'avx2' else ''} "
              f"calibrating and timing ...", file=sys.stderr, flush=True)
        subprocess.run(cmd, env=env, check=True)
        results[isa] = json.loads(out.read_text(encoding="utf-8"))
        _print(isa, results[isa])
    doc = {"bench": "calibration", "preset": args.preset, "scene": "bench-room", "isa": results}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(args.json), doc)
    print(f"Wrote {args.json}")
    return 0


def _print(isa: str, r: dict) -> None:
    c = r["calibration"]
    print(f"[{isa}] torch capability {r['machine']['torch_capability']}; calibration {c['seconds_median']:.1f} s "
          f"median (max {c['seconds_max']:.1f}); chose: {c['plans'][0]['describe']}")
    for name, t in r["plans"].items():
        print(f"[{isa}]   {name:<10} {t['step_ms']:7.1f} ms/step  {t['rays_per_s']:8.0f} rays/s  "
              f"render 160x120 {t['render_ms']:7.0f} ms   ({t['describe']})")
    print(f"[{isa}]   calibrated : preset = {r['ratio_step_calibrated_to_preset']:.3f} (steps), "
          f"{r['ratio_render_calibrated_to_preset']:.3f} (render)")


def _worker(args) -> int:
    import torch

    from cloudstudio.bench.nerf import build_datasets, load_scene
    from cloudstudio.io.atomic import atomic_write_json
    from cloudstudio.nerf.calibrate import calibrate
    from cloudstudio.nerf.compute import ComputePlan, apply_plan
    from cloudstudio.nerf.config import preset
    from cloudstudio.nerf.machine import describe, load_average
    from cloudstudio.nerf.render_api import TrainedModel, render_view
    from cloudstudio.nerf.trainer import TrainConfig, Trainer

    load_before = load_average()
    threads0 = torch.get_num_threads()
    runs = []
    for _ in range(args.repeats):
        c = calibrate(preset(args.preset))
        torch.set_num_threads(threads0)
        runs.append({"seconds": c.seconds, "plan": c.plan.to_dict(), "describe": c.plan.describe(),
                     "timings_ms": c.timings_ms, "chunk_ms": c.chunk_ms, "why": c.why, "rounds": c.rounds})
    plans = {"calibrated": ComputePlan.from_dict(runs[0]["plan"]), "preset": ComputePlan.from_dict(PRESET_BEFORE),
             "float32": ComputePlan.from_dict(FLOAT32)}
    scene, train_idx, test_idx, _ = load_scene("bench-room", Path(args.work), None, {})
    train, held = build_datasets(scene, train_idx, test_idx, 1.0)
    cfg = TrainConfig.for_preset(args.preset, device="cpu", early_stop=False, max_steps=10**9)
    cfg.model.steps_per_eval_batch = 0
    trainer = Trainer(cfg, train, held, None)
    trainer.warm_up()
    names = list(plans)
    steps: dict[str, list[float]] = {n: [] for n in names}
    for turn in range(args.turns + 1):
        order = names[turn % len(names):] + names[:turn % len(names)]
        for name in order:
            apply_plan(plans[name], trainer.model)
            trainer.step()
            trainer.step()
            if turn > 0:  # turn 0 warms each plan up
                steps[name] += trainer.step_seconds[-2:]
    intr = held.intrinsics[0].without_distortion()
    small = intr.scaled(160 / intr.width, 120 / intr.height)
    c2w = scene.c2w[test_idx[0]]
    renders: dict[str, list[float]] = {n: [] for n in names}
    tm = TrainedModel.from_trainer(trainer)
    for r in range(4):
        for name in names:
            apply_plan(plans[name], tm.model)
            t0 = time.perf_counter()
            render_view(tm, small, c2w)
            if r > 0:
                renders[name].append(time.perf_counter() - t0)
    rays = cfg.model.train_num_rays_per_batch
    table = {}
    for name in names:
        ms = 1000 * statistics.median(steps[name])
        table[name] = {"plan": plans[name].to_dict(), "describe": plans[name].describe(), "step_ms": round(ms, 2),
                       "rays_per_s": round(rays / ms * 1000, 1),
                       "render_ms": round(1000 * statistics.median(renders[name]), 1)}
    secs = [r["seconds"] for r in runs]
    result = {"machine": describe(), "load_before": load_before, "load_after": load_average(),
              "calibration": {"seconds": secs, "seconds_median": statistics.median(secs), "seconds_max": max(secs),
                              "plans": runs, "same_choice_every_time": len({json.dumps(r["plan"]) for r in runs}) == 1},
              "plans": table, "turns": args.turns, "steps_per_turn": 2,
              "ratio_step_calibrated_to_preset": round(table["calibrated"]["step_ms"] / table["preset"]["step_ms"], 4),
              "ratio_render_calibrated_to_preset": round(table["calibrated"]["render_ms"] / table["preset"]["render_ms"], 4)}
    atomic_write_json(Path(args.json), result)
    return 0
