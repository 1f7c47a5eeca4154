"""Start the editor: `cloudstudio edit [PROJECT]`, `cloudstudio` alone, `cloudstudio demo`.

``run_editor(project, lang, screenshot, after, script)`` opens the window on `project` (None: the
last project, else the demo project if present, else an empty window with Open buttons; see
editor.ui.recent), runs the main loop and ends the process with the exit status.

Main loop: Open3D's ``run_one_tick`` (it waits up to ~10 ms for input, measured) followed by our
own wall-clock tick (render loop, panels, script), so timing never depends on a tick count
(DESIGN.md section 7). The gap between two iterations is recorded in ``LoopStats``: the longest
one is the worst stall a user would feel.

Exit: Open3D 0.19's GUI crashes (SIGSEGV) or hangs when its window or Application is torn down
(measured here under Xvfb with `Window.close()`, `Application.quit()` and interpreter exit), so
after the loop ends and every worker is cancelled and joined (training saves its checkpoint),
stdio is flushed and the process ends with ``os._exit(status)``. ``run_editor`` therefore only
returns when the GUI could not start (status 2, with the reason on stderr).

--screenshot PATH: wait until the field image shows at full resolution (or --after SECONDS; with
no trained model, until the proxy has been drawn for a second), save a PNG of the window, exit 0.
Thread affinity: the main thread.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class LoopStats:
    gaps_s: list[float] = field(default_factory=list)

    def add(self, gap: float) -> None:
        self.gaps_s.append(gap)


def screenshot_script(path: Path, after: float | None, has_model: bool) -> list[dict]:
    """The actions behind --screenshot / --after."""
    if after is not None:
        wait = {"do": "wait", "seconds": float(after)}
    elif has_model:
        wait = {"do": "wait_field", "level": "full", "timeout": 600}
    else:
        wait = {"do": "wait_proxy", "seconds": 1.0}
    return [wait, {"do": "screenshot", "path": str(path)}, {"do": "quit"}]


def _gui_available() -> str | None:
    """None when a window can be opened, else why not."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        return ("There is no display to open the editor window on (DISPLAY is not set). Run it on "
                "a desktop, or start a virtual one: `Xvfb :99 -screen 0 1280x800x24 &` then "
                "`DISPLAY=:99 cloudstudio edit ...`.")
    return None


# The GIL's switch interval: a thread that wants the GIL waits this long before it forces the
# holder to let go. The main loop takes the GIL back many times a tick (every Python callback
# Open3D makes), each time behind the field-render thread's Python between torch calls, so the
# waits add up (a convoy); Python's default is 5 ms.
SWITCH_INTERVAL_S = 0.0005


def build_editor(project: Path | None, lang: str, field_max_side: int = 320):
    """Initialise Open3D's Application and open the editor window (main thread)."""
    from cloudstudio.editor.ui import recent
    from cloudstudio.editor.ui.window import EditorWindow
    from open3d.visualization import gui
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gui.Application.instance.initialize()
    editor = EditorWindow(language=lang, field_max_side=field_max_side)
    chosen = recent.choose_project(project)
    if chosen is not None:
        try:
            editor.open_project(chosen)
        except Exception as exc:  # noqa: BLE001 - the window opens anyway, with the dialog
            editor.report_exception(exc)
    return editor


def run_loop(editor, script=None, stats: LoopStats | None = None, bench=None) -> int:
    """Run until the editor is done; returns its exit status."""
    from open3d.visualization import gui
    app = gui.Application.instance
    last = time.perf_counter()
    while not editor.done:
        if not app.run_one_tick():
            break
        editor.tick()
        if script is not None:
            script.tick()
        if bench is not None:
            bench(editor)
        now = time.perf_counter()
        if stats is not None:
            stats.add(now - last)
        last = now
    return editor.exit_code


def run_editor(project: Path | None = None, lang: str = "en", screenshot: Path | None = None,
               after: float | None = None, script: str | None = None, field_max_side: int = 320) -> int:
    """Open the editor (see the module docstring); ends the process with the exit status."""
    from cloudstudio.editor import i18n
    if lang not in i18n.LANGUAGES:
        print(f"Unknown language '{lang}'; use one of {', '.join(i18n.LANGUAGES)}.", file=sys.stderr)
        return 2
    why = _gui_available()
    if why is not None:
        print(why, file=sys.stderr)
        return 2
    os.environ.setdefault("XDG_RUNTIME_DIR", f"/tmp/runtime-{os.getuid()}")
    Path(os.environ["XDG_RUNTIME_DIR"]).mkdir(mode=0o700, exist_ok=True)
    from cloudstudio.editor.ui.script import ScriptRunner, parse_script
    actions = parse_script(script) if script else []
    editor = build_editor(Path(project) if project else None, lang, field_max_side)
    if screenshot is not None:
        from cloudstudio.nerf import checkpoint as ckpt
        has_model = editor.project is not None and ckpt.has_checkpoint(editor.project / "model")
        actions += screenshot_script(Path(screenshot), after, has_model)
    runner = ScriptRunner(editor, actions) if actions else None
    code = 1
    try:
        code = run_loop(editor, runner)
        editor.shutdown()
        if runner is not None and runner.failed:
            code = 3
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)  # see the module docstring: Open3D's teardown crashes
