"""`cloudstudio bench editor PROJECT`: the editor's responsiveness, measured in the real window.

Runs the editor in this process under the current X display (or a private Xvfb it starts when
DISPLAY is unset), on a COPY of PROJECT (training writes PROJECT/model), driven by a script:

1. the camera rests at the first capture camera: rest -> first field image (1/8) and -> full;
2. orbit 90 deg over 3 s with no training: proxy redraw rate = camera-moved frames per second;
3. train (the project's preset, resumed if it has a model) for --train-seconds while orbiting in
   bursts (30 deg over 2 s, then 3 s still, so rest->field renders happen during training too);
   every main-loop gap is recorded: the longest is the worst stall, the target is < 100 ms;
4. screenshots editor-en.png, then the language switched, editor-es.png; training cancelled
   (it saves its checkpoint); quit.

Figures (JSON, --json, default bench/results/editor.json): loop_gap_ms {median, p99, max} for the
training phase, for the idle orbit and for the screenshots + language switch (while training); proxy_fps_orbit; field rungs [{divisor, size,
seconds_from_move, render_seconds, during_training}]; rest_to_first_ms / rest_to_full_ms (the
first still-camera ladder, no training); peak_rss_gb (ru_maxrss of this process), rss_gb
sampled each second, and the sum with the training process's (training runs in a child process,
nerf.train_process); loadavg before and after; device; steps trained. Absolute times depend on
the machine and its load: quote them with the loadavg.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().strip()
    except OSError:
        return "n/a"


def _rss_gb(pid: int | str = "self") -> float:
    """Resident memory of a process from /proc (Linux; 0 elsewhere), in 10^9 bytes."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024 / 1e9
    except OSError:
        pass
    return 0.0


def _children_rss_gb() -> float:
    """Resident memory of this process's direct children (the training process), 10^9 bytes."""
    me, total = os.getpid(), 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == me:
            total += _rss_gb(stat.parent.name)
    return total


def _ensure_display() -> subprocess.Popen | None:
    if os.environ.get("DISPLAY"):
        return None
    n = next(n for n in range(150, 250) if not Path(f"/tmp/.X11-unix/X{n}").exists())
    proc = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while not Path(f"/tmp/.X11-unix/X{n}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    os.environ["DISPLAY"] = f":{n}"
    return proc


def _copy_project(src: Path, work: Path) -> Path:
    dst = work / src.name
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("exports", "logs"), dirs_exist_ok=True)
    return dst


def _script(train_s: float, shots: Path) -> list[dict]:
    bursts = []
    for _ in range(max(1, int(train_s // 5))):
        bursts += [{"do": "orbit", "degrees": 30, "seconds": 2.0}, {"do": "wait", "seconds": 3.0}]
    return [{"do": "wait_jobs", "timeout": 300}, {"do": "mark", "phase": "still"},
            {"do": "wait_field", "level": "full", "timeout": 600},
            {"do": "mark", "phase": "orbit"}, {"do": "orbit", "degrees": 90, "seconds": 3.0},
            {"do": "mark", "phase": "after_orbit"}, {"do": "wait_field", "level": "full", "timeout": 600},
            {"do": "mark", "phase": "training"}, {"do": "train", "snapshot_every_s": 10.0},
            *bursts,
            # the screenshots and the language switch are user actions, not training: their
            # main-loop gaps are reported apart (loop_gap_ms_shots), training still running
            {"do": "mark", "phase": "shots"}, {"do": "screenshot", "path": str(shots / "editor-en.png")},
            {"do": "language", "lang": "es"}, {"do": "wait", "seconds": 0.5},
            {"do": "screenshot", "path": str(shots / "editor-es.png")},
            {"do": "mark", "phase": "end"}, {"do": "cancel_training"}, {"do": "wait_jobs", "timeout": 300},
            {"do": "quit"}]


class _Recorder:
    """Called once per main-loop iteration (main thread): gaps per phase, motion, memory."""

    def __init__(self, stall_traces: Path | None = None) -> None:
        self.stall_traces = open(stall_traces, "w") if stall_traces else None  # noqa: SIM115
        self.phase = "start"
        self.gaps: dict[str, list[float]] = {}
        self.moves: dict[str, int] = {}
        self.t_phase: dict[str, float] = {}
        self.last = time.perf_counter()
        self.rss: list[float] = []
        self.rss_children: list[float] = []
        self.t_rss = 0.0
        self.moved_before = 0
        self.rung_index: dict[str, int] = {}
        self.stalls: list[dict] = []

    def set_phase(self, phase: str, editor) -> None:
        self.phase = phase
        self.t_phase[phase] = time.perf_counter()
        self.rung_index[phase] = len(editor.view.stats.rungs)

    def __call__(self, editor) -> None:
        now = time.perf_counter()
        gap = now - self.last
        self.gaps.setdefault(self.phase, []).append(gap)
        if gap > 0.1:  # what ran meanwhile, to tell a stall's cause
            self.stalls.append({"ms": round(gap * 1000, 1), "phase": self.phase,
                                "at_s": round(now - self.t_phase.get(self.phase, now), 2),
                                "jobs": [s.title for s in editor.state.jobs if s.active],
                                "rendering": editor.view.loop.phase.value == "rendering"})
        self.last = now
        if self.stall_traces is not None:
            # faulthandler's watchdog is a C thread: it dumps every thread's stack even while
            # another thread holds the GIL, which is what tells a GIL stall from a render one
            import faulthandler
            faulthandler.cancel_dump_traceback_later()
            self.stall_traces.write(f"--- tick at {now:.3f} phase {self.phase}\n")
            self.stall_traces.flush()
            faulthandler.dump_traceback_later(0.1, file=self.stall_traces)
        moved = editor.view.stats.frames_with_motion
        self.moves[self.phase] = self.moves.get(self.phase, 0) + moved - self.moved_before
        self.moved_before = moved
        if now - self.t_rss >= 1.0:
            self.rss.append(_rss_gb())
            self.rss_children.append(_children_rss_gb())
            self.t_rss = now


def _stats(values: list[float]) -> dict:
    import numpy as np
    if not values:
        return {}
    a = np.asarray(values) * 1000
    return {"median": round(float(np.median(a)), 2), "p99": round(float(np.percentile(a, 99)), 2),
            "max": round(float(a.max()), 2), "count": len(a)}


def _figures(rec: _Recorder, editor, t_train: float | None, steps: int) -> dict:
    rungs = []
    for r in editor.view.stats.rungs:
        rungs.append({"divisor": r.divisor, "size": list(r.size), "render_seconds": round(r.render_seconds, 3),
                      "seconds_from_move": None if r.seconds_from_move is None else round(r.seconds_from_move, 3),
                      "seconds_from_request": round(r.seconds_from_request, 3)})
    for phase, start in sorted(rec.rung_index.items(), key=lambda kv: kv[1]):
        for r in rungs[start:]:
            r["phase"] = phase
    after = [r for r in rungs if r.get("phase") == "after_orbit"]
    orbit_s = rec.t_phase.get("after_orbit", 0) - rec.t_phase.get("orbit", 0)
    return {
        "loop_gap_ms_training": _stats(rec.gaps.get("training", [])),
        "loop_gap_ms_orbit": _stats(rec.gaps.get("orbit", [])),
        "loop_gap_ms_shots": _stats(rec.gaps.get("shots", [])),
        "proxy_fps_orbit": round(rec.moves.get("orbit", 0) / orbit_s, 1) if orbit_s > 0 else None,
        # from the orbit's last camera move (so the rest_ms debounce is included) to the image
        "rest_to_first_ms": round(after[0]["seconds_from_move"] * 1000, 1) if after else None,
        "rest_to_full_ms": round(after[-1]["seconds_from_move"] * 1000, 1)
        if after and after[-1]["divisor"] == 1 else None,
        "loop_gap_ms_after_orbit_render": _stats(rec.gaps.get("after_orbit", [])),
        "rungs": rungs, "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 3),
        "rss_gb_max_sampled": round(max(rec.rss), 3) if rec.rss else None,
        # the editor plus its training process, sampled together each second
        "rss_gb_with_training_process_max": round(max(a + b for a, b in zip(rec.rss, rec.rss_children)), 3)
        if rec.rss else None, "steps_trained": steps,
        "rest_ms": editor.view.loop.config.rest_ms, "field_max_side": editor.view.max_side,
        "stalls_over_100ms": len(rec.stalls),
        "worst_stalls": sorted(rec.stalls, key=lambda s: -s["ms"])[:8],
    }


def main(args) -> int:
    import torch
    torch.set_num_threads(2)
    xvfb = _ensure_display()
    os.environ.setdefault("XDG_RUNTIME_DIR", tempfile.mkdtemp(prefix="xdg-"))
    from cloudstudio.editor.ui.app import build_editor, run_loop
    from cloudstudio.editor.ui.script import ScriptRunner
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench-editor-"))
    project = _copy_project(Path(args.project), work)
    shots = Path(args.screenshots)
    shots.mkdir(parents=True, exist_ok=True)
    load_before = _loadavg()
    editor = build_editor(project, "en", args.field_size)
    rec = _Recorder(Path(args.stall_traces) if args.stall_traces else None)
    script = ScriptRunner(editor, _script(args.train_seconds, shots))
    script._start_mark = lambda a: rec.set_phase(a["phase"], editor)  # the bench's own action
    t0 = time.perf_counter()
    code = run_loop(editor, script, bench=rec)
    steps = editor.panels["train"].last_step
    figures = {"project": str(args.project), "loadavg_before": load_before, "loadavg_after": _loadavg(),
               "device": str(torch.device("cuda" if torch.cuda.is_available() else "cpu")),
               "seconds": round(time.perf_counter() - t0, 1), "script_ok": not script.failed,
               **_figures(rec, editor, rec.t_phase.get("training"), steps)}
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    from cloudstudio.io.atomic import atomic_write_json
    from cloudstudio.bench.machine_record import with_machine
    atomic_write_json(out, with_machine(figures))
    print(json.dumps({k: v for k, v in figures.items() if k not in ("rungs", "worst_stalls")}, indent=1))
    editor.shutdown()
    if xvfb is not None:
        xvfb.terminate()
    sys.stdout.flush()
    os._exit(code or (0 if not script.failed else 3))  # Open3D's GUI teardown crashes (see editor.ui.app)
