"""Training in a process of its own, driven over pipes: the editor's trainer (and the shape of a
remote one, DESIGN §11).

Why a process: a training thread inside the editor shares the GUI's GIL. Each training step runs
Python between its torch calls, and whenever the main loop wanted the GIL back it waited behind
that thread and behind the threads its OpenMP teams kept busy. The editor bench measured 200 to
480 ms main-loop stalls that way, even with the workers' priority lowered. In its own process,
training competes only for the CPU, at a lower priority (``nice``), and a crash there cannot take
the window down. (Lowering the priority of threads inside the editor instead made it worse in one
way: the main thread then waited for the GIL behind a low-priority thread that got no CPU.)

Protocol: one JSON object per line (``parse_event`` checks each line the parent reads).
- child -> parent (its stdout; anything else the child prints goes to its stderr, the log file):
  ``{"event": "started", "step": int, "resumed": bool, "preset": str, "fit": str}``
  ``{"event": "progress", "step": int, "total": int, "samples": [[step, loss, psnr, eval_psnr|null], ...]}``
  ``{"event": "snapshot", "path": str, "step": int}`` the model weights at that step, in a state
  file (nerf.checkpoint.save_state_file; load it with render_api.TrainedModel.load_file)
  ``{"event": "proxy", "path": str, "step": int, "points": int}`` the viewport's proxy cloud
  baked from that snapshot (nerf.bake.bake_proxy) in an .npz (``points`` (N, 3) float32 capture
  coordinates, ``colors`` (N, 3) uint8, ``step``; ``load_proxy`` reads it), every
  ``ProcessSettings.proxy_every_s`` seconds and at the end (so the editor shows the final one when
  it next opens the project, without baking it again)
  ``{"event": "warning", "step": int, "message": str}`` once, when training is not converging
  (nerf/convergence.py: held-out PSNR flat while the training views fit badly; the message names
  the measured likely cause and what to do)
  ``{"event": "done", "record": {reason, steps, train_seconds, eval_psnr, preset}}`` (always last
  on success; the checkpoint is saved before it)
  ``{"event": "error", "user": bool, "what": str, "fix": str, "detail": str}`` (last on failure)
- parent -> child (its stdin): ``pause``, ``resume``, ``cancel`` (stop after this step, save,
  report done with reason "cancelled"). End of input means the parent has gone: cancel.
SIGINT and SIGTERM also cancel.
Arguments: the project folder, ``--config`` a TrainConfig JSON file, ``--settings`` a
``ProcessSettings`` JSON object (how often to report; its defaults are the editor's).

Units: seconds, decibels. Thread affinity: ``TrainProcess`` methods from one thread of the
parent (the editor's training job); the child runs ``child_main`` on its main thread plus one
thread that reads commands.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cloudstudio.io.child_process import (
    ChildProcess,
    Emitter,
    JsonSettings,
    error_fields,
    protocol_stream,
    start_command_reader,
)

EVENTS = ("started", "progress", "snapshot", "proxy", "warning", "done", "error")
COMMANDS = ("pause", "resume", "cancel")
SNAPSHOT_NAME = "preview.pt"


class ProtocolError(ValueError):
    """A line from the training process that is not a valid event."""


@dataclass(frozen=True)
class ProcessSettings(JsonSettings):
    """How the training process reports to its parent (sent to it as JSON, like the
    TrainConfig); the only place these defaults live. Seconds; ``proxy_every_s`` < 0: no
    proxies; ``proxy_views``: capture cameras a proxy is baked from (nerf.proxy.proxy_cameras);
    ``nice``: how far below the parent the process runs (the window and the field render it
    waits for come first)."""

    snapshot_every_s: float = 10.0
    metrics_every_s: float = 0.2
    proxy_every_s: float = 30.0
    proxy_views: int = 12
    nice: int = 10

    def __post_init__(self) -> None:
        self.check_types()
        if self.proxy_views < 1:
            raise ValueError(f"ProcessSettings.proxy_views must be at least 1, got {self.proxy_views}")


def parse_event(line: str) -> dict[str, Any]:
    """One protocol line -> its event dict (module docstring); raises ProtocolError."""
    try:
        ev = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ProtocolError(f"not JSON: {line[:80]!r}") from exc
    if not isinstance(ev, dict) or ev.get("event") not in EVENTS:
        raise ProtocolError(f"not an event: {line[:80]!r}")
    kind = ev["event"]
    need = {"started": ("step",), "progress": ("step", "total", "samples"), "snapshot": ("path", "step"),
            "proxy": ("path", "step", "points"), "warning": ("step", "message"), "done": ("record",),
            "error": ("what",)}[kind]
    missing = [k for k in need if k not in ev]
    if missing:
        raise ProtocolError(f"{kind} event without {', '.join(missing)}")
    if kind == "progress":
        for s in ev["samples"]:
            if not (isinstance(s, list) and len(s) == 4 and all(isinstance(v, int | float | None) for v in s)):
                raise ProtocolError(f"bad sample {s!r}")
    return ev


def load_proxy(path: Path | str):
    """(points (N, 3) float32, colors (N, 3) uint8, step int) of a proxy file (no pickles)."""
    import numpy as np
    try:
        with np.load(path, allow_pickle=False) as z:
            points, colors = np.asarray(z["points"], np.float32), np.asarray(z["colors"], np.uint8)
            step = int(z["step"])
    except (OSError, KeyError, ValueError) as exc:
        raise ProtocolError(f"proxy file {path} is unreadable: {exc}") from exc
    if points.ndim != 2 or points.shape[1:] != (3,) or colors.shape != points.shape:
        raise ProtocolError(f"proxy file {path} holds points {points.shape} and colours {colors.shape}")
    return points, colors, step


# ---------------------------------------------------------------------------------- parent side
class TrainProcess(ChildProcess):
    """The parent's handle on one training process (io.child_process.ChildProcess)."""

    @classmethod
    def start(cls, project: Path, config_json: str, log_path: Path,
              settings: ProcessSettings = ProcessSettings()) -> TrainProcess:
        """Start ``python -m cloudstudio.nerf.train_process`` on ``project`` with that TrainConfig
        JSON (resuming PROJECT/model when it holds a checkpoint) and ``settings``; its stderr goes
        to ``log_path`` (appended)."""
        import tempfile
        with tempfile.NamedTemporaryFile("w", suffix=".json", prefix="cloudstudio-train-", delete=False) as f:
            f.write(config_json)
        args = [str(project), "--config", f.name, "--settings", settings.to_json()]
        return super().start("cloudstudio.nerf.train_process", args, log_path, cleanup=[Path(f.name)])

    def send(self, command: str) -> bool:
        """Write one command (COMMANDS); False when the process is gone."""
        if command not in COMMANDS:
            raise ValueError(f"unknown command {command!r}")
        return super().send(command)

    def events(self) -> Iterator[dict[str, Any]]:
        """Parsed events until the process closes its output."""
        for line in self.lines():
            yield parse_event(line)


# ---------------------------------------------------------------------------------- child side
def _finite(x: float | None) -> float | None:
    import math
    return None if x is None or not math.isfinite(x) else float(x)


def _write_snapshot(trainer, path: Path) -> Path:
    from cloudstudio.nerf import checkpoint as ckpt
    state = trainer.state_dict()
    keep = ("config_json", "step", "num_images", "to_model", "scene_fit", "model")
    return ckpt.save_state_file(path, {k: state[k] for k in keep})


class _ProxyBaker:
    """Bakes the viewport's proxy in the training process (between steps), at most every
    ``every_s`` seconds, the first at the first snapshot; the cloud goes to PROJECT/model/proxy.npz."""

    def __init__(self, project: Path, every_s: float, n_views: int, emit: Emitter) -> None:
        self.project, self.every_s, self.n_views, self.emit = project, every_s, n_views, emit
        self.t_last: float | None = None
        self.cameras = None

    def maybe(self, trainer, final: bool = False) -> None:
        """Bake if due (always when ``final``, unless proxies are off)."""
        now = time.monotonic()
        if self.every_s < 0 or (not final and self.t_last is not None and now - self.t_last < self.every_s):
            return
        from cloudstudio.nerf.data import load_project_scene
        from cloudstudio.nerf.proxy import proxy_cameras, save_proxy
        from cloudstudio.nerf.render_api import TrainedModel
        if self.cameras is None:
            scene = load_project_scene(self.project)
            self.cameras = proxy_cameras(list(zip(scene.intrinsics, scene.c2w)), self.n_views)
        path, n = save_proxy(self.project, TrainedModel.from_trainer(trainer), self.cameras, trainer.step_count)
        self.t_last = time.monotonic()
        self.emit("proxy", path=str(path), step=trainer.step_count, points=n)


def _on_command(control):
    """stdin commands -> TrainControl; end of input (the parent has gone) -> cancel."""
    def on(cmd: str) -> None:
        if cmd == "pause":
            control.pause()
        elif cmd == "resume":
            control.resume()
        elif cmd in ("cancel", "eof"):
            control.cancel()
    return on


def child_main(argv: list[str] | None = None) -> int:
    """The training process (module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m cloudstudio.nerf.train_process")
    parser.add_argument("project")
    parser.add_argument("--config", required=True, help="TrainConfig JSON file")
    parser.add_argument("--settings", type=ProcessSettings.from_json, default=ProcessSettings(),
                        help="ProcessSettings JSON (default: its defaults)")
    args = parser.parse_args(argv)
    settings: ProcessSettings = args.settings
    if settings.nice > 0 and hasattr(os, "nice"):
        os.nice(settings.nice)  # before torch starts its threads: they inherit it
    emit = protocol_stream()  # stray prints (Python or C) go to the log, never into the protocol
    try:
        return _train(Path(args.project), Path(args.config), settings, emit)
    except BaseException as exc:  # noqa: BLE001 - every failure must reach the parent
        from cloudstudio.nerf.trainer import TrainingDiverged
        if isinstance(exc, TrainingDiverged):
            emit("error", user=True, what=f"Training failed: {exc}.",
                 fix="The last good model is kept; train again with a fresh start.", detail="")
        else:
            emit("error", **error_fields(exc))
        return 1


def _train(project: Path, config_file: Path, settings: ProcessSettings, emit: Emitter) -> int:
    import signal

    from cloudstudio.nerf.trainer import TrainConfig, TrainControl
    from cloudstudio.nerf.training import build_trainer, run_record, train_stage

    control = TrainControl()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: control.cancel())
    start_command_reader(_on_command(control))
    cfg = TrainConfig.from_json(config_file.read_text(encoding="utf-8"), str(config_file))
    trainer = build_trainer(project, cfg, control)
    resumed = trainer.resume()
    emit("started", step=trainer.step_count, resumed=resumed, preset=cfg.preset,
         fit=str(trainer.fit.reasons or "nerfacto defaults"))
    snapshot_path = project / "model" / SNAPSHOT_NAME
    buffer: list[list] = []
    clock = {"metrics": time.monotonic(), "snapshot": time.monotonic()}

    def flush(total: int) -> None:
        if buffer:
            emit("progress", step=buffer[-1][0], total=total, samples=list(buffer))
            buffer.clear()
        clock["metrics"] = time.monotonic()

    proxy = _ProxyBaker(project, settings.proxy_every_s, settings.proxy_views, emit)

    def snapshot(final: bool = False) -> None:
        emit("snapshot", path=str(_write_snapshot(trainer, snapshot_path)), step=trainer.step_count)
        clock["snapshot"] = time.monotonic()
        proxy.maybe(trainer, final)

    from cloudstudio.nerf.convergence import ConvergenceWatch
    watch = ConvergenceWatch()
    warnings: list[dict] = []

    def on_progress(p) -> None:
        buffer.append([p.step, _finite(p.loss), _finite(p.psnr), _finite(p.eval_psnr)])
        msg = watch.check(trainer, p)
        if msg:
            warnings.append({"step": p.step, "message": msg})
            emit("warning", step=p.step, message=msg)
        now = time.monotonic()
        if now - clock["metrics"] >= settings.metrics_every_s:
            flush(p.total_steps)
        if now - clock["snapshot"] >= settings.snapshot_every_s:
            snapshot()

    with train_stage(project, trainer, cfg, resumed, "train (editor process)") as record:
        summary = trainer.run(on_progress)
        record.update(run_record(trainer, summary), eval_psnr=_finite(summary.eval_psnr), editor=True)
        if warnings:
            record["warnings"] = warnings
    flush(cfg.total_steps)
    snapshot(final=True)
    emit("done", record={k: v for k, v in dict(record).items() if isinstance(v, str | int | float | bool | None)})
    return 0


if __name__ == "__main__":
    sys.exit(child_main())
