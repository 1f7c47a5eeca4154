"""`cloudstudio bench nerf-lockstep`: ours and nerfstudio 1.1.5's nerfacto, step by step, from the
SAME initial weights on the SAME rays with the SAME sampling jitter.

Why: the equal-iteration target asks for our PSNR within 0.5 dB of nerfstudio's. On cup, one run
of either at ~150 iterations moves by more than that with the seed alone (bench nerf's single
runs: see the closing notes), so two independent runs compare seeds, not implementations. Started
from identical weights and fed identical batches, a faithful implementation must match
nerfstudio's losses to float rounding at first, and stay close later: Adam with eps = 1e-15 turns
rounding-level gradient differences on rarely hit table rows into full lr-sized steps, so the two
trajectories drift apart slowly, as two runs of nerfstudio itself would with different float
summation orders.

Protocol, both sides:
- batches: ``--steps`` training batches of 4096 rays, exactly the ones our Trainer draws (its
  batch generator, seeded ``cfg.seed``), and the Trainer's fixed held-out eval rays; one tensor file
  (``torch.save`` of plain tensors; every load here uses ``weights_only=True``);
- model: preset nerfacto, camera optimiser off on both (its SO3xR3 is a separate module; this
  compares the field, sampler, renderer, losses and optimiser), every hash level hashed
  (HashGridConfig.dense_coarse_levels False: nerfstudio's torch HashEncoding has no dense levels)
  and nerfstudio's torch SH input (FieldConfig.sh_input "nerfstudio-torch"). Everything else is
  the production path: our Trainer.step, the C++ hash grid, fused Adam, the ray kernels;
- jitter: before step k's forward the stratified-sampling random numbers come from a
  torch.Generator seeded 1000 + k (ours: the Trainer's sample generator, reseeded by a
  BEFORE_STEP callback; the worker routes torch.rand, which nerfstudio's samplers call, to it);
- weights: the worker saves nerfstudio's freshly initialised state dict before its first step and
  ours copies it in (``load_nerfstudio_init``; names below);
- the worker (``NSENV/bin/python -P bench/nerf_lockstep.py worker SPEC.json``) imports only the
  standard library at module level; it runs nerfstudio's model, losses, Adam + exponential decay
  and callbacks exactly as ns-train's Trainer.train_iteration does (a group with no gradients is
  not stepped: ns's rule, and torch's Adam skipping a grad of None is the same on ours).
  Predictions of the eval rays come back as tensors and both PSNRs are computed here.
Both run at once, one torch thread each (ours starts when the worker has written the weights).

Name mapping (nerfstudio -> ours): field.mlp_base.model.0.hash_table -> field.encoding.table;
field.mlp_base.model.1.layers.i -> the i-th Linear of field.mlp_base; field.mlp_head.layers.i ->
field.mlp_head; field.embedding_appearance.embedding.weight -> field.embedding_appearance.weight;
proposal_networks.k.mlp_base.0.hash_table / .1.layers.i -> proposal_networks.k.encoding.table / net.

JSON (``--json``): {"scene", "steps", "marks": [[step, nerfstudio_psnr, ours_psnr], ...],
"max_abs_diff_db", "rgb_loss": {"first_steps_max_rel_diff", "median_rel_diff"}, "seconds": {...},
"protocol", "loadavg"}.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

MARKS = (26, 52, 78, 104, 130, 154)  # nerfstudio's 30-minute cup run made 154 iterations here
JITTER_SEED = 1000
FIRST_STEPS = 10  # the per-step rgb losses must agree to float rounding over these


# ----------------------------------------------------------------------------- cloudstudio side
def add_parser(bench_subparsers) -> None:
    p = bench_subparsers.add_parser(
        "nerf-lockstep", help="ours and nerfstudio's nerfacto from the same weights on the same batches",
        description="Train ours (preset nerfacto) and nerfstudio 1.1.5's nerfacto side by side from identical "
                    "initial weights on identical rays and jitter; report both held-out PSNRs at equal steps.")
    p.add_argument("--scene", default="cup", help="cup (default), figurine, bench-room or a synthetic scene name")
    p.add_argument("--steps", type=int, default=MARKS[-1], help=f"training steps (default {MARKS[-1]})")
    p.add_argument("--image-scale", type=float, default=None, help="as bench nerf (default 0.5 for real scenes)")
    p.add_argument("--json", required=True, help="write the results here")
    p.add_argument("--work", required=True, help="working folder (batches, nerfstudio's weights and outputs)")
    p.add_argument("--data", default=None, help="folder of the shared data (default ../shared/data)")
    p.add_argument("--ns-env", default=None, help="nerfstudio's venv (default $CLOUDSTUDIO_NS_ENV, else nsenv beside the checkout)")
    p.set_defaults(func=main)


def lockstep_config(image_scale: float):
    """Our TrainConfig for the lock-step: preset nerfacto, camera optimiser off, nerfstudio's
    torch layouts (all levels hashed, its SH input), no early stop."""
    from cloudstudio.nerf.trainer import TrainConfig

    cfg = TrainConfig.for_preset("nerfacto", device="cpu", early_stop=False, image_scale=image_scale)
    m = cfg.model
    m.camera_opt.mode = "off"
    m.field.grid.dense_coarse_levels = False
    m.proposal_nets = tuple(dataclasses.replace(p, dense_coarse_levels=False) for p in m.proposal_nets)
    m.field.sh_input = "nerfstudio-torch"
    m.steps_per_eval_batch = 0
    return cfg


def draw_batches(train, cfg, steps: int) -> list:
    """The RayBatches our Trainer draws in its first ``steps`` steps (same generator, same order)."""
    import torch

    g = torch.Generator().manual_seed(cfg.seed)
    return [train.sample(cfg.model.train_num_rays_per_batch, g) for _ in range(steps)]


def load_nerfstudio_init(model, state: dict) -> None:
    """Copy nerfstudio's initial weights (its state-dict names) into our NerfactoModel ``model``,
    built with ``lockstep_config`` (raises on any shape mismatch)."""
    import torch
    from torch import nn

    def linears(module) -> list[nn.Linear]:
        return [m for m in module.modules() if isinstance(m, nn.Linear)]

    def put(dst: torch.Tensor, key: str) -> None:
        src = state[key]
        if tuple(dst.shape) != tuple(src.shape):
            raise ValueError(f"{key}: nerfstudio {tuple(src.shape)} vs ours {tuple(dst.shape)}")
        dst.copy_(src)

    def put_mlp(module, prefix: str) -> None:
        for i, lin in enumerate(linears(module)):
            put(lin.weight, f"{prefix}.{i}.weight")
            put(lin.bias, f"{prefix}.{i}.bias")
        if f"{prefix}.{len(linears(module))}.weight" in state:
            raise ValueError(f"{prefix}: nerfstudio has more layers than ours")

    f = model.field
    with torch.no_grad():
        put(f.encoding.table, "field.mlp_base.model.0.hash_table")
        put_mlp(f.mlp_base, "field.mlp_base.model.1.layers")
        put_mlp(f.mlp_head, "field.mlp_head.layers")
        put(f.embedding_appearance.weight, "field.embedding_appearance.embedding.weight")
        for k, net in enumerate(model.proposal_networks):
            put(net.encoding.table, f"proposal_networks.{k}.mlp_base.0.hash_table")
            put_mlp(net.net, f"proposal_networks.{k}.mlp_base.1.layers")


def psnr(pred, rgb) -> float:
    """PSNR (dB) of predictions (n, 3) against rgb (n, 3), clamped as the bench's evaluation."""
    from cloudstudio.nerf.evaluate import psnr_from_mse
    return psnr_from_mse(float(((pred.clamp(0, 1) - rgb) ** 2).mean()))


def run_ours(trainer, steps: int, log_rows: list, eval_preds: dict) -> float:
    """Train ``trainer`` ``steps`` steps with the lock-step jitter; evaluate at MARKS. -> seconds."""
    import torch

    from cloudstudio.nerf.model import render_in_chunks
    from cloudstudio.nerf.trainer import CallbackPoint

    trainer.add_callback(CallbackPoint.BEFORE_STEP, lambda t, step: t.sample_rng.manual_seed(JITTER_SEED + step))
    t0 = time.perf_counter()
    for k in range(steps):
        r = trainer.step()
        log_rows.append({"rgb": 10.0 ** (-r.psnr / 10.0), "loss": r.loss})  # StepResult.psnr is of the rgb term
        if k + 1 in MARKS or k + 1 == steps:
            b = trainer._eval_batch
            model = trainer.model
            model.eval()
            try:
                with torch.no_grad():
                    out = render_in_chunks(model, model.make_rays(b.origins, b.directions, None), 4096)
            finally:
                model.train()
            eval_preds[k + 1] = out.rgb
    return time.perf_counter() - t0


def run(args) -> dict:
    import torch

    from cloudstudio.bench.nerf import REAL_SCALE, REAL_SCENES, build_datasets, load_scene
    from cloudstudio.bench.nerfstudio import ns_env_dir
    from cloudstudio.io.errors import InputError
    from cloudstudio.nerf.trainer import Trainer

    env = ns_env_dir(args.ns_env)
    if not (env / "bin" / "python").is_file():
        raise InputError(f"nerfstudio's venv '{env}' is missing.", "Run: bash bench/install_nerfstudio.sh")
    if args.steps < 1:
        raise InputError(f"--steps {args.steps}: at least one step is needed.", "Pass a positive number.")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    scale = args.image_scale if args.image_scale is not None else (REAL_SCALE if args.scene in REAL_SCENES else 1.0)
    scene, train_idx, test_idx, split = load_scene(args.scene, work, Path(args.data) if args.data else None, {})
    train, held = build_datasets(scene, train_idx, test_idx, scale)
    cfg = lockstep_config(scale)
    torch.set_num_threads(1)
    trainer = Trainer(cfg, train, held, None)
    batches = draw_batches(train, cfg, args.steps)
    ev = trainer._eval_batch
    bfile = work / "lockstep-batches.pt"
    torch.save({"origins": torch.stack([b.origins for b in batches]),
                "directions": torch.stack([b.directions for b in batches]),
                "camera_indices": torch.stack([b.camera_indices for b in batches]),
                "rgb": torch.stack([b.rgb for b in batches]), "num_images": torch.tensor(len(train)),
                "near": torch.tensor(cfg.model.near_plane), "far": torch.tensor(cfg.model.far_plane),
                "ev_origins": ev.origins, "ev_directions": ev.directions}, bfile)
    out = work / "nerfstudio-lockstep"
    out.mkdir(exist_ok=True)
    for f in ("init.pt", "preds.pt", "log.json"):
        (out / f).unlink(missing_ok=True)
    spec = {"batches": str(bfile), "steps": args.steps, "marks": [m for m in MARKS if m <= args.steps] + [args.steps],
            "out": str(out), "threads": 1, "jitter_seed": JITTER_SEED}
    (out / "spec.json").write_text(json.dumps(spec))
    print(f"nerfstudio worker: {env}/bin/python, {args.steps} steps, log {out / 'worker.log'}", file=sys.stderr)
    with open(out / "worker.log", "w", encoding="utf-8") as fh:
        proc = subprocess.Popen([str(env / "bin" / "python"), "-P", str(Path(__file__).resolve()), "worker",
                                 str(out / "spec.json")], stdout=fh, stderr=subprocess.STDOUT)
        while not (out / "init.pt").is_file():
            if proc.poll() is not None:
                raise RuntimeError(f"nerfstudio's worker exited ({proc.returncode}) before writing its weights; "
                                   f"see {out / 'worker.log'}")
            time.sleep(1.0)
        load_nerfstudio_init(trainer.model, torch.load(out / "init.pt", weights_only=True))
        rows: list = []
        preds: dict = {}
        ours_s = run_ours(trainer, args.steps, rows, preds)
        rc = proc.wait()
    if rc != 0:
        raise RuntimeError(f"nerfstudio's worker failed ({rc}); see {out / 'worker.log'}")
    ns_log = json.loads((out / "log.json").read_text(encoding="utf-8"))
    ns_preds = torch.load(out / "preds.pt", weights_only=True)
    marks = [[k, psnr(ns_preds[str(k)], ev.rgb), psnr(preds[k], ev.rgb)] for k in sorted(preds)]
    rel = [abs(o["rgb"] - n["rgb"]) / max(abs(n["rgb"]), 1e-12) for o, n in zip(rows, ns_log["steps"])]
    rel_sorted = sorted(rel)
    load = Path("/proc/loadavg")
    return {"scene": args.scene, "steps": args.steps, "split": split, "resolution": [held.intrinsics[0].width,
            held.intrinsics[0].height], "eval_rays": len(ev.rgb),
            "marks": marks, "max_abs_diff_db": max(abs(n - o) for _, n, o in marks),
            "rgb_loss": {"first_steps_max_rel_diff": max(rel[:FIRST_STEPS]),
                         "median_rel_diff": rel_sorted[len(rel_sorted) // 2]},
            "per_step": {"ours": rows, "nerfstudio": ns_log["steps"]},
            "seconds": {"ours": round(ours_s, 1), "nerfstudio": ns_log["seconds"]},
            "protocol": "same initial weights (nerfstudio's), same batches and jitter; preset nerfacto, camera "
                        "optimiser off, all hash levels hashed, nerfstudio's torch SH input (bench/nerf_lockstep.py)",
            "loadavg": load.read_text().split()[:3] if load.is_file() else []}


def main(args) -> int:
    rec = run(args)
    print(f"{'step':>5} {'nerfstudio':>11} {'ours':>8} {'diff':>7}")
    for k, n, o in rec["marks"]:
        print(f"{k:5d} {n:11.3f} {o:8.3f} {o - n:+7.3f}")
    print(f"max |diff| {rec['max_abs_diff_db']:.3f} dB; rgb loss, first {FIRST_STEPS} steps: max relative "
          f"difference {rec['rgb_loss']['first_steps_max_rel_diff']:.2e}; seconds ours {rec['seconds']['ours']}, "
          f"nerfstudio {rec['seconds']['nerfstudio']}")
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    from cloudstudio.bench.machine_record import with_machine
    path.write_text(json.dumps(with_machine(rec), indent=2) + "\n")
    print(f"wrote {path}", file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------- worker (nerfstudio's venv)
def _worker(spec_path: str) -> None:
    import torch
    from nerfstudio.cameras.rays import RayBundle
    from nerfstudio.configs.method_configs import method_configs
    from nerfstudio.data.scene_box import SceneBox
    from nerfstudio.engine.callbacks import TrainingCallbackAttributes, TrainingCallbackLocation

    spec = json.loads(Path(spec_path).read_text(encoding="utf-8"))
    out = Path(spec["out"])
    torch.set_num_threads(int(spec["threads"]))
    B = torch.load(spec["batches"], weights_only=True)
    gen = torch.Generator()
    plain_rand = torch.rand

    def rand(*shape, generator=None, **kw):  # nerfstudio's samplers draw their jitter from torch.rand
        dev = kw.pop("device", None)
        r = plain_rand(*shape, generator=gen, **kw)
        return r if dev is None else r.to(dev)

    mc = method_configs["nerfacto"].pipeline.model
    mc.implementation, mc.camera_optimizer.mode = "torch", "off"
    mc.near_plane, mc.far_plane = float(B["near"]), float(B["far"])
    torch.manual_seed(42)  # ns-train's machine.seed
    model = mc.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])),
                     num_train_data=int(B["num_images"]), metadata={}, device="cpu", grad_scaler=None)
    model.train()
    # only now: nerfstudio draws its hash tables with torch.rand too, and they must be the ones
    # ns-train's seed gives (drawn from another generator, the same nerfstudio on the same cup
    # batches reached 17.51 dB instead of 18.71 at step 104: the init draw alone moves it that much)
    torch.rand = rand
    tmp = out / "init.pt.tmp"
    torch.save({k: v.detach().clone() for k, v in model.state_dict().items()}, tmp)
    tmp.rename(out / "init.pt")
    callbacks = model.get_training_callbacks(TrainingCallbackAttributes(optimizers=None, grad_scaler=None,
                                                                        pipeline=None, trainer=None))
    groups = model.get_param_groups()
    oc = method_configs["nerfacto"].optimizers
    opts = {}
    for g, params in groups.items():
        opt = oc[g]["optimizer"].setup(params=params)
        opts[g] = (opt, oc[g]["scheduler"].setup().get_scheduler(optimizer=opt, lr_init=oc[g]["optimizer"].lr))

    def bundle(o, d, c):
        return RayBundle(origins=o, directions=d, pixel_area=torch.ones(o.shape[0], 1),
                         camera_indices=c.reshape(-1, 1).long())

    rows, preds, t0 = [], {}, time.perf_counter()
    for step in range(int(spec["steps"])):
        for cb in callbacks:
            cb.run_callback_at_location(step, TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
        for opt, _ in opts.values():
            opt.zero_grad()
        gen.manual_seed(int(spec["jitter_seed"]) + step)
        outputs = model(bundle(B["origins"][step], B["directions"][step], B["camera_indices"][step]))
        batch = {"image": B["rgb"][step]}
        losses = model.get_loss_dict(outputs, batch, model.get_metrics_dict(outputs, batch))
        sum(losses.values()).backward()
        for g, (opt, sched) in opts.items():
            if any(p.grad is not None for p in groups[g]):
                opt.step()
            sched.step()
        for cb in callbacks:
            cb.run_callback_at_location(step, TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
        rows.append({"rgb": float(losses["rgb_loss"]), "loss": float(sum(losses.values())),
                     "interlevel": float(losses["interlevel_loss"]), "distortion": float(losses["distortion_loss"])})
        if step + 1 in spec["marks"]:
            model.eval()
            with torch.no_grad():
                n = B["ev_origins"].shape[0]
                zeros = torch.zeros(n, dtype=torch.long)
                rgb = [model(bundle(B["ev_origins"][i:i + 4096], B["ev_directions"][i:i + 4096], zeros[i:i + 4096]))["rgb"]
                       for i in range(0, n, 4096)]
            model.train()
            preds[str(step + 1)] = torch.cat(rgb)
            print(f"step {step + 1}: {time.perf_counter() - t0:.0f} s", flush=True)
    torch.save(preds, out / "preds.pt")
    (out / "log.json").write_text(json.dumps({"steps": rows, "seconds": round(time.perf_counter() - t0, 1)}))


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "worker":
    _worker(sys.argv[2])
