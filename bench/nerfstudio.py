"""nerfstudio 1.1.5's nerfacto on the same data as `cloudstudio bench nerf`, measured the same way.

Two halves in one file:
- the cloudstudio side (``write_dataset``, ``fixed_pixels``, ``run``, ``time_to_reach``,
  ``compare``), imported by bench/nerf.py;
- the WORKER (``_worker``, run as ``NSENV/bin/python bench/nerfstudio.py worker SPEC.json``), which
  runs inside nerfstudio's own venv (bench/install_nerfstudio.sh) and imports only the standard
  library at module level, so cloudstudio never imports nerfstudio and nerfstudio never imports
  cloudstudio.

Same data: ``write_dataset`` writes, as PNG, exactly the pixels our RayDatasets hold (already
scaled to the bench resolution and undistorted), with their pinhole intrinsics and capture-frame
poses, into a nerfstudio transforms.json (OpenGL camera axes, as nerfstudio reads it) whose
``train_filenames`` / ``val_filenames`` / ``test_filenames`` are our splits. nerfstudio 1.1.5's
nerfstudio-data parser honours these explicit lists before any ``--eval-mode`` (and raises when a
split's list is missing, so val is written too: its trainer's eval split is "val"); the worker
checks that its eval dataset holds exactly our held-out files.

Same measure: the worker is ``ns-train nerfacto ... nerfstudio-data`` (its own CLI entry point,
in-process; ``python -P`` so this file, named like the package, does not shadow it) with
``Trainer.train_iteration`` wrapped to time each iteration (perf_counter; the
first iteration is the untimed warm-up, as ours) and, at each due point, to render the SAME
fixed held-out pixels our trainer evaluates (``fixed_pixels``: the trainer's ``eval_rays``
draw), from nerfstudio's own eval cameras (its normalised frame) in eval mode. Predictions go
back as .npy and the PSNR is computed here with cloudstudio.nerf.evaluate, so both curves are
measured identically; at the end the worker also renders full held-out images (PSNR/SSIM with
our code). nerfstudio's own periodic evals, image evals and checkpoints are switched off (they
would cost minutes per call on this CPU and are not part of its training time anyway).
Time budget: nerfstudio has none, so the worker stops after ``minutes`` of timed iterations
(``--max-num-iterations`` bounds the steps). Its peak memory: RUSAGE_CHILDREN ru_maxrss.
"""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

# nerfstudio's own venv: $CLOUDSTUDIO_NS_ENV, else the folder `nsenv` beside the checkout (where
# bench/install_nerfstudio.sh puts it by default)
DEFAULT_ENV = Path(__file__).resolve().parents[2] / "nsenv"
NS_CURVE_POINTS = 10  # each point costs a 4096-ray render at nerfstudio's speed (not counted as training)
NS_FLAGS = ("--machine.device-type", "cpu", "--pipeline.model.implementation", "torch",
            "--vis", "tensorboard", "--steps-per-eval-batch", "1000000000",
            "--steps-per-eval-image", "1000000000", "--steps-per-eval-all-images", "1000000000",
            "--steps-per-save", "1000000000", "--save-only-latest-checkpoint", "True")


def ns_env_dir(explicit: str | None = None) -> Path:
    return Path(explicit or os.environ.get("CLOUDSTUDIO_NS_ENV") or DEFAULT_ENV)


# ----------------------------------------------------------------------------- data
def write_dataset(train, held, scene, train_idx: list[int], test_idx: list[int], folder: Path) -> Path:
    """Write our two RayDatasets as a nerfstudio dataset in ``folder``; -> its transforms.json.

    Images ``images/train_NNN.png`` / ``images/test_NNN.png`` in split order (test_j is our
    held-out view j); poses are the scene's capture-frame c2w of those indices."""
    import numpy as np
    from cloudstudio.io.atomic import atomic_write_json
    from cloudstudio.io.dataset import SceneData, save_transforms_json
    from PIL import Image

    (folder / "images").mkdir(parents=True, exist_ok=True)
    paths, intrs = [], []
    for prefix, data in (("train", train), ("test", held)):
        for k in range(len(data)):
            p = folder / "images" / f"{prefix}_{k:03d}.png"
            Image.fromarray(data.pixels[int(data.offsets[k]):int(data.offsets[k + 1])].numpy()
                            .reshape(data.intrinsics[k].height, data.intrinsics[k].width, 3)).save(p)
            paths.append(p)
            intrs.append(data.intrinsics[k])
    c2w = np.concatenate([scene.c2w[train_idx], scene.c2w[test_idx]])
    n = len(train_idx)
    out = SceneData(paths, intrs, c2w, up=scene.up, train_indices=list(range(n)),
                    test_indices=list(range(n, n + len(test_idx))))
    path = save_transforms_json(out, folder / "transforms.json")
    doc = json.loads(path.read_text(encoding="utf-8"))
    doc["val_filenames"] = list(doc["test_filenames"])  # nerfstudio's trainer evaluates "val"
    doc.pop("up", None)
    atomic_write_json(path, doc)
    return path


def fixed_pixels(held, n: int, seed: int):
    """(n, 3) int64 [view, row, col] of the held-out pixels the Trainer's fixed eval rays use
    (its draw: ``held.sample(n, Generator().manual_seed(seed + 12345))``), and their rgb (n, 3)."""
    import torch

    flat = torch.randint(0, held.num_pixels, (n,), generator=torch.Generator().manual_seed(seed + 12345))
    cam = torch.searchsorted(held.offsets, flat, right=True) - 1
    local = flat - held.offsets[cam]
    w = held.widths[cam]
    return torch.stack([cam, local // w, local % w], dim=-1), held.pixels[flat].float() / 255.0


# ----------------------------------------------------------------------------- comparison
def time_to_reach(curve: list[list[float]], target: float) -> float | None:
    """Seconds at which ``curve`` ([[seconds, psnr], ...], increasing seconds) first reaches
    ``target`` dB, linearly interpolated between the two points around the crossing (the first
    point's time when it is already there); None when it never does."""
    prev = None
    for s, p in curve:
        if p >= target:
            if prev is None or prev[1] >= target:
                return float(s)
            s0, p0 = prev
            return float(s0 + (target - p0) / (p - p0) * (s - s0))
        prev = (s, p)
    return None


def compare(ours_curve: list[list[float]], ns_psnr: float, ns_seconds: float) -> dict:
    """The ``vs`` block: nerfstudio's final PSNR and seconds, and the time ours needs to reach
    that PSNR over nerfstudio's seconds (None, with ``reason``, when ours never reaches it)."""
    t = time_to_reach(ours_curve, ns_psnr)
    out = {"nerfstudio_psnr": ns_psnr, "nerfstudio_seconds": ns_seconds,
           "time_to_nerfstudio_psnr_ratio": None if t is None else t / ns_seconds,
           "ours_seconds_to_nerfstudio_psnr": t}
    if t is None:
        best = max((p for _, p in ours_curve), default=float("nan"))
        out["reason"] = f"ours never reached {ns_psnr:.2f} dB (best {best:.2f} dB on the same rays)"
    return out


# ----------------------------------------------------------------------------- the bench's step
def _signature(result: dict, pix, rgb) -> dict:
    import hashlib
    h = hashlib.sha256(pix.numpy().tobytes() + rgb.numpy().tobytes()).hexdigest()[:16]
    return {"scene": result["scene"], "resolution": result["resolution"], "views": result["views"],
            "eval_rays": result["eval_rays"], "seed": result["seed"], "pixels_sha256": h}


def _measure(raw: dict, held, rgb) -> dict:
    """nerfstudio's predictions -> PSNR/SSIM with cloudstudio.nerf.evaluate (same code as ours)."""
    import numpy as np
    from cloudstudio.nerf.evaluate import psnr, ssim

    gt = rgb.numpy().reshape(-1, 1, 3)
    points = [[n, s, psnr(np.load(f).reshape(-1, 1, 3), gt)] for n, s, f in raw["points"]]
    full = [(psnr(np.load(f), held.image(j)), ssim(np.load(f), held.image(j))) for j, f in enumerate(raw["full"])]
    steps, secs = int(raw["steps"]), float(raw["seconds"])
    cpu = raw.get("points_cpu") or []
    return {"version": "1.1.5", "curve": [[s, p] for _, s, p in points], "curve_steps": points,
            "curve_cpu": [[c, p] for c, (_, _, p) in zip(cpu, points)] if len(cpu) == len(points) else None,
            "train_cpu_seconds": raw.get("cpu_seconds"),
            "iterations": steps, "train_seconds": secs, "s_per_iter": secs / max(steps - 1, 1),
            "cpu_s_per_iter": raw.get("cpu_seconds", 0.0) / max(steps - 1, 1),
            "test_psnr": float(np.mean([a for a, _ in full])) if full else None,
            "test_ssim": float(np.mean([b for _, b in full])) if full else None,
            "test_views_rendered": len(full), "warmup_seconds": raw.get("warmup_seconds"),
            "peak_rss_mb": raw.get("peak_rss_mb"), "wall_seconds": raw.get("wall_seconds"),
            "torch": raw.get("torch"), "flags": list(NS_FLAGS),
            "dataparser": "nerfstudio-data --downscale-factor 1, explicit train/val/test_filenames"}


def remeasure(folder: Path, held, pix, rgb, sig: dict) -> dict:
    """The nerfstudio block of a kept worker run folder (WORK/nerfstudio/run), measured again."""
    import numpy as np
    from cloudstudio.io.errors import InputError

    if not (folder / "result.json").is_file() or not np.array_equal(np.load(folder / "pixels.npy"), pix.numpy()):
        raise InputError(f"'{folder}' is not a finished nerfstudio run on these fixed rays.",
                         "Point --ns-result at WORK/nerfstudio/run of a run on the same scene and resolution.")
    raw = json.loads((folder / "result.json").read_text(encoding="utf-8"))
    parent = folder / "parent.json"
    if parent.is_file():
        raw.update(json.loads(parent.read_text(encoding="utf-8")))
    return dict(_measure(raw, held, rgb), signature=sig, remeasured_from=str(folder))


def add_nerfstudio(result: dict, args, scene, train, held, train_idx, test_idx, work: Path) -> None:
    """Add "nerfstudio", "vs" (and with ``args.equal_iterations`` "equal_iterations") to ``result``;
    nerfstudio runs now, after ours (or its block comes from ``args.ns_result``)."""
    from cloudstudio.io.errors import InputError

    pix, rgb = fixed_pixels(held, result["eval_rays"], result["seed"])
    sig = _signature(result, pix, rgb)
    if args.ns_result and Path(args.ns_result).is_dir():
        ns = remeasure(Path(args.ns_result), held, pix, rgb, sig)
    elif args.ns_result:
        ns = json.loads(Path(args.ns_result).read_text(encoding="utf-8")).get("nerfstudio")
        if not ns or ns.get("signature") != sig:
            raise InputError(f"'{args.ns_result}' holds no nerfstudio run on these data (scene, resolution, "
                             "split and fixed rays must match).", "Run with --vs nerfstudio without --ns-result.")
    else:
        minutes = args.ns_minutes if args.ns_minutes is not None else args.minutes
        dataset = write_dataset(train, held, scene, train_idx, test_idx, work / "nerfstudio" / "data")
        points = NS_CURVE_POINTS
        every_s = math.inf if minutes is None else minutes * 60 / points
        every_n = 10**9 if args.ns_max_steps is None else max(1, math.ceil(args.ns_max_steps / points))
        raw = run(dataset, work / "nerfstudio" / "run", pix, minutes, args.ns_max_steps, every_s, every_n,
                  args.ns_full_views, args.ns_env)
        ns = dict(_measure(raw, held, rgb), signature=sig, load_after=_loadavg(),
                  command_minutes=minutes, command_max_steps=args.ns_max_steps)
    result["nerfstudio"] = ns
    result["vs"] = compare(result["curve"], ns["curve"][-1][1], ns["train_seconds"])
    if ns.get("curve_cpu") and ns.get("train_cpu_seconds"):  # the same ratio on CPU seconds
        cpu = compare(result["curve_cpu"], ns["curve"][-1][1], ns["train_cpu_seconds"])
        result["vs"]["cpu_seconds"] = {"nerfstudio_cpu_seconds": ns["train_cpu_seconds"],
                                       "time_to_nerfstudio_psnr_ratio": cpu["time_to_nerfstudio_psnr_ratio"],
                                       "ours_cpu_seconds_to_nerfstudio_psnr": cpu["ours_seconds_to_nerfstudio_psnr"]}
    if args.equal_iterations:
        result["equal_iterations"] = equal_iterations(ns, args, train, held, result)


def equal_iterations(ns: dict, args, train, held, result: dict) -> dict:
    """Train ours with preset nerfacto for nerfstudio's iterations, evaluated at its steps."""
    from cloudstudio.bench.nerf import train_ours
    from cloudstudio.nerf.evaluate import evaluate_views

    steps = [int(p[0]) for p in ns["curve_steps"]]
    trainer, summary, points, _warm = train_ours("nerfacto", train, held, None, max(steps), args.device,
                                                 result["image_scale"], result["eval_rays"], set(steps), False)
    ours = {int(n): p for n, _, p, _ in points}
    rows = [[n, ours[n], p] for n, _, p in ns["curve_steps"] if int(n) in ours]
    views = ns.get("test_views_rendered") or 0  # as many full views as nerfstudio rendered
    full = evaluate_views(trainer.model, held, trainer.cfg.model.eval_num_rays_per_chunk, views) if views else None
    ours_spi = summary.seconds / max(summary.steps, 1)
    ours_cpu_spi = sum(trainer.step_cpu_seconds) / max(len(trainer.step_cpu_seconds), 1)
    return {"preset": "nerfacto", "rows": rows, "row_format": ["step", "ours_psnr", "nerfstudio_psnr"],
            "max_abs_psnr_diff_db": max(abs(a - b) for _, a, b in rows),
            "final_psnr_diff_db": rows[-1][1] - rows[-1][2],
            "ours_test_psnr": full.mean_psnr if full else None, "nerfstudio_test_psnr": ns["test_psnr"],
            "test_views": views,
            "ours_s_per_iter": ours_spi, "nerfstudio_s_per_iter": ns["s_per_iter"],
            "s_per_iter_ratio": ns["s_per_iter"] / ours_spi, "ours_iterations": summary.steps,
            "ours_cpu_s_per_iter": ours_cpu_spi, "nerfstudio_cpu_s_per_iter": ns.get("cpu_s_per_iter"),
            "cpu_s_per_iter_ratio": (ns.get("cpu_s_per_iter") or 0.0) / ours_cpu_spi if ours_cpu_spi else None,
            "ours_curve": [[s, p] for _, s, p, _ in points],
            "ours_peak_rss_mb_upper_bound": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "load_after": _loadavg()}


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text(encoding="utf-8").strip()
    except OSError:
        return "unavailable"


# ----------------------------------------------------------------------------- run
def run(dataset: Path, work: Path, pixels, minutes: float | None, max_steps: int | None,
        eval_every_s: float, eval_every_steps: int, full_views: int | None, env: str | None = None,
        threads: int = 2) -> dict:
    """Run the worker in nerfstudio's venv; -> {"points": [[step, seconds, rgb.npy], ...],
    "full": [npy per held-out view], "wall_seconds", "peak_rss_mb" (children), "log"}."""
    import numpy as np
    from cloudstudio.io.errors import InputError

    py = ns_env_dir(env) / "bin" / "python"
    if not py.is_file():
        raise InputError(f"nerfstudio's environment '{py.parent.parent}' does not exist.",
                         "Run `bash bench/install_nerfstudio.sh` (or set CLOUDSTUDIO_NS_ENV).")
    work.mkdir(parents=True, exist_ok=True)
    np.save(work / "pixels.npy", pixels.numpy())
    spec = {"dataset": str(dataset.parent), "out": str(work), "minutes": minutes,
            "max_steps": max_steps or 10**7, "eval_every_s": eval_every_s if math.isfinite(eval_every_s) else 1e18,
            "eval_every_steps": eval_every_steps, "full_views": full_views, "threads": threads}
    (work / "spec.json").write_text(json.dumps(spec, indent=2), encoding="utf-8")
    env_vars = dict(os.environ, TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD="1", OMP_NUM_THREADS=str(threads),
                    MKL_NUM_THREADS=str(threads), PYTHONNOUSERSITE="1")
    env_vars.pop("PYTHONPATH", None)
    log = work / "ns-train.log"
    budget = (minutes or 0) * 60 * 3 + 1800  # a hung run must not block the bench forever
    t0 = time.monotonic()
    with open(log, "w", encoding="utf-8") as fh:
        proc = subprocess.run([str(py), "-P", str(Path(__file__).resolve()), "worker", str(work / "spec.json")],
                              stdout=fh, stderr=subprocess.STDOUT, env=env_vars, timeout=budget, check=False)
    result_file = work / "result.json"
    if proc.returncode != 0 or not result_file.is_file():
        tail = log.read_text(encoding="utf-8", errors="replace")[-3000:]
        raise RuntimeError(f"nerfstudio's run failed (exit {proc.returncode}); log {log}:\n{tail}")
    out = json.loads(result_file.read_text(encoding="utf-8"))
    out["wall_seconds"] = round(time.monotonic() - t0, 1)
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)
    out["log"] = str(log)
    (work / "parent.json").write_text(json.dumps({k: out[k] for k in ("wall_seconds", "peak_rss_mb")}), encoding="utf-8")
    return out


# ----------------------------------------------------------------------------- worker (ns venv)
def _eval_pixels(pipeline, pix, chunk: int = 4096):
    """rgb (n, 3) of the fixed pixels from nerfstudio's eval cameras, eval mode."""
    import torch
    from nerfstudio.model_components.ray_generators import RayGenerator

    dm = pipeline.datamanager
    gen = RayGenerator(dm.eval_dataset.cameras.to(pipeline.device))
    pipeline.eval()
    try:
        with torch.no_grad():
            bundle = gen(pix.to(pipeline.device))
            rgb = [pipeline.model(bundle[i:i + chunk])["rgb"] for i in range(0, len(bundle), chunk)]
    finally:
        pipeline.train()
    return torch.cat(rgb).clamp(0, 1).cpu().numpy()


def _full_views(pipeline, n: int | None, out: Path) -> list[str]:
    import numpy as np
    import torch

    cams = pipeline.datamanager.eval_dataset.cameras
    files = []
    pipeline.eval()
    with torch.no_grad():
        for j in range(len(cams) if n is None else min(n, len(cams))):
            rgb = pipeline.model.get_outputs_for_camera(cams[j:j + 1].to(pipeline.device))["rgb"]
            files.append(str(out / f"full_{j:03d}.npy"))
            np.save(files[-1], rgb.clamp(0, 1).cpu().numpy().astype(np.float32))
    return files


def _worker(spec_path: str) -> None:
    import numpy as np
    import torch

    spec = json.loads(Path(spec_path).read_text(encoding="utf-8"))
    torch.set_num_threads(spec["threads"])
    out = Path(spec["out"])
    pix = torch.from_numpy(np.load(out / "pixels.npy"))
    from nerfstudio.engine import trainer as ns_trainer

    st = {"n": 0, "seconds": 0.0, "next_t": spec["eval_every_s"], "points": [], "points_cpu": []}
    budget = None if spec["minutes"] is None else spec["minutes"] * 60
    original = ns_trainer.Trainer.train_iteration

    def point(self) -> None:
        f = out / f"pixels_{st['n']:06d}.npy"
        np.save(f, _eval_pixels(self.pipeline, pix))
        st["points"].append([st["n"], round(st["seconds"], 3), str(f)])
        st["points_cpu"].append(round(st.get("cpu_seconds", 0.0), 3))
        print(f"[bench] step {st['n']} train {st['seconds']:.1f} s: evaluated", flush=True)

    def train_iteration(self, step):
        t0, c0 = time.perf_counter(), time.process_time()
        result = original(self, step)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if st["n"] == 0:  # warm-up: the first iteration is not timed (as ours)
            st["warmup_seconds"] = dt
            _check_split(self.pipeline, pix)
        else:
            st["seconds"] += dt
            st["cpu_seconds"] = st.get("cpu_seconds", 0.0) + dc
        st["n"] += 1
        done = st["n"] >= spec["max_steps"] or (budget is not None and st["seconds"] >= budget)
        if done or st["seconds"] >= st["next_t"] or st["n"] % spec["eval_every_steps"] == 0:
            point(self)
            while st["next_t"] <= st["seconds"]:
                st["next_t"] += spec["eval_every_s"]
        if done:
            full = _full_views(self.pipeline, spec["full_views"], out)
            doc = {"points": st["points"], "full": full, "steps": st["n"], "seconds": round(st["seconds"], 3),
                   "cpu_seconds": round(st.get("cpu_seconds", 0.0), 3), "points_cpu": st["points_cpu"],
                   "warmup_seconds": st.get("warmup_seconds"), "test_files": _test_names(self.pipeline),
                   "torch": torch.__version__}
            (out / "result.json").write_text(json.dumps(doc, indent=1), encoding="utf-8")
            print("[bench] done", flush=True)
            sys.exit(0)
        return result

    ns_trainer.Trainer.train_iteration = train_iteration
    sys.argv = ["ns-train", "nerfacto", *NS_FLAGS, "--max-num-iterations", str(spec["max_steps"] + 1),
                "--output-dir", str(out / "ns-output"), "--experiment-name", "bench", "--timestamp", "run",
                "nerfstudio-data", "--data", spec["dataset"], "--downscale-factor", "1"]
    from nerfstudio.scripts.train import entrypoint
    entrypoint()
    raise SystemExit("ns-train returned before the bench's budget was spent")


def _test_names(pipeline) -> list[str]:
    return [Path(p).name for p in pipeline.datamanager.eval_dataset._dataparser_outputs.image_filenames]


def _check_split(pipeline, pix) -> None:
    """nerfstudio's eval views must be exactly our held-out views, in our order."""
    names = _test_names(pipeline)
    want = [f"test_{j:03d}.png" for j in range(len(names))]
    train = [Path(p).name for p in pipeline.datamanager.train_dataset._dataparser_outputs.image_filenames]
    if names != want or any(not n.startswith("train_") for n in train) or int(pix[:, 0].max()) >= len(names):
        raise SystemExit(f"nerfstudio's split differs from ours: eval {names[:5]}..., train {train[:5]}...")


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "worker":
    _worker(sys.argv[2])
