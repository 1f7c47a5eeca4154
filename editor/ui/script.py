"""A scripted driver for the editor: a JSON list of actions run on the main loop, one at a time.

Used by `cloudstudio edit --script FILE|JSON`, --screenshot, the GUI tests and bench/editor.py.
Each action is ``{"do": NAME, ...}``; it starts on one tick and is polled on the next ones until
it is done or its ``timeout`` (seconds, default 120) passes (then the script fails, exit status
3). Each finished action prints one line ``EDITOR-SCRIPT {json}`` on stdout (name, seconds, ok,
and what it produced), which the tests parse.

Actions: ``train`` {steps, preset?, fresh?, snapshot_every_s?} start training; ``wait_step``
{step} until training reached it (or ended); ``wait_jobs`` until no job is active; ``pause`` /
``resume`` / ``cancel_training``; ``wait`` {seconds}; ``orbit`` {degrees, seconds?} move the
camera (spread over `seconds` at display rate); ``wait_field`` {level: "first"|"full"} until the
field image shows; ``wait_proxy`` until the proxy has been drawn a few frames; ``screenshot``
{path}; ``select`` {u, v} (fractions of the viewport) pick an object; ``select_id`` {id};
``rename`` {name}; ``merge`` / ``split``; ``export`` {what: ply|mesh|png|mp4, path, width?}; ``language``
{lang}; ``open`` {path}; ``quit``. Saved views and sessions: ``save_view``; export ``mp4`` with
``along: "saved"`` flies through the saved views; ``camera`` records the viewport c2w (OpenCV
axes, capture units); ``share`` until the session code shows (info ``code``); ``wait_viewers``
{count}; ``join`` {code} until the first leader pose is shown; ``look_around`` {free};
``stop_session``.

Thread affinity: main thread (called from EditorWindow's loop).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

DEFAULT_TIMEOUT_S = 120.0


def parse_script(text_or_path: str) -> list[dict[str, Any]]:
    """A script from a JSON string or a file; InputError if it is not a list of {"do": ...}."""
    from cloudstudio.io.errors import InputError
    p = Path(text_or_path)
    text = p.read_text(encoding="utf-8") if not text_or_path.lstrip().startswith("[") and p.is_file() \
        else text_or_path
    try:
        actions = json.loads(text)
    except ValueError as exc:
        raise InputError(f"The editor script is not valid JSON ({exc}).",
                         'Give a JSON list such as [{"do": "train", "steps": 20}, {"do": "quit"}].') from exc
    if not isinstance(actions, list) or not all(isinstance(a, dict) and "do" in a for a in actions):
        raise InputError("The editor script must be a JSON list of objects with a \"do\" key.",
                         'For example [{"do": "wait_proxy"}, {"do": "screenshot", "path": "a.png"}].')
    return actions


class ScriptRunner:
    """Runs actions against an EditorWindow; ``tick()`` once per loop iteration."""

    def __init__(self, editor, actions: list[dict[str, Any]]) -> None:
        self.editor, self.actions = editor, list(actions)
        self.current: dict[str, Any] | None = None
        self.t_start = 0.0
        self.failed = False
        self.results: list[dict[str, Any]] = []

    def tick(self) -> None:
        if self.editor.done:
            return
        now = time.monotonic()
        if self.current is None:
            if not self.actions:
                return
            self.current, self.t_start = self.actions.pop(0), now
            self.info: dict[str, Any] = {}
            getattr(self, f"_start_{self.current['do']}", lambda a: None)(self.current)
        a = self.current
        if getattr(self, f"_poll_{a['do']}", lambda a: True)(a):
            self._finish(True)
        elif now - self.t_start > float(a.get("timeout", DEFAULT_TIMEOUT_S)):
            self._finish(False)
            self.failed = True
            self.editor.quit(3)

    def _finish(self, ok: bool) -> None:
        rec = {"do": self.current["do"], "ok": ok, "seconds": round(time.monotonic() - self.t_start, 3),
               **self.info}
        self.results.append(rec)
        print("EDITOR-SCRIPT " + json.dumps(rec, default=str), flush=True)
        self.current = None

    # ------------------------------------------------------------------ training
    def _start_train(self, a) -> None:
        panel = self.editor.panels["train"]
        if "preset" in a:
            self.editor.state.preset = a["preset"]
        every = float(a["snapshot_every_s"]) if "snapshot_every_s" in a else None  # None: the panel's
        panel.start(max_steps=a.get("steps"), fresh=bool(a.get("fresh", False)), snapshot_every_s=every,
                    early_stop=False)

    def _poll_wait_step(self, a) -> bool:
        panel = self.editor.panels["train"]
        status = panel._status()
        self.info["step"] = panel.last_step
        return panel.last_step >= int(a["step"]) or (status is not None and not status.active)

    def _poll_wait_jobs(self, a) -> bool:
        return not any(s.active for s in self.editor.state.jobs)

    def _start_pause(self, a) -> None:
        self.editor.panels["train"].pause()

    def _poll_pause(self, a) -> bool:
        status = self.editor.panels["train"]._status()
        self.info["phase"] = None if status is None else status.phase
        return status is None or status.phase != "running"

    def _start_resume(self, a) -> None:
        self.editor.panels["train"].resume()

    def _start_cancel_training(self, a) -> None:
        self.editor.panels["train"].cancel()

    def _poll_wait(self, a) -> bool:
        return time.monotonic() - self.t_start >= float(a.get("seconds", 1.0))

    # ------------------------------------------------------------------ view
    def _poll_orbit(self, a) -> bool:
        seconds = float(a.get("seconds", 0.0))
        degrees = float(a.get("degrees", 30.0))
        done_f = 1.0 if seconds <= 0 else min(1.0, (time.monotonic() - self.t_start) / seconds)
        step = degrees * done_f - self.info.get("turned", 0.0)
        if step:
            self.editor.view.orbit(step)
            self.info["turned"] = self.info.get("turned", 0.0) + step
        return done_f >= 1.0

    def _poll_wait_field(self, a) -> bool:
        view = self.editor.view
        self.info["level"] = view.stats.shown_level
        return view.full_showing if a.get("level", "full") == "full" else view.field_showing

    def _poll_wait_proxy(self, a) -> bool:
        return time.monotonic() - self.t_start >= float(a.get("seconds", 1.0))

    def _start_screenshot(self, a) -> None:
        self.info["path"] = a["path"]
        self.editor.capture_window(Path(a["path"]), lambda p: self.info.update(saved=True))

    def _poll_screenshot(self, a) -> bool:
        return bool(self.info.get("saved"))

    # ------------------------------------------------------------------ objects
    def _start_select(self, a) -> None:
        panel, f = self.editor.panels["objects"], self.editor.view.widget.frame
        panel.last_pick = None
        panel.pick(float(a["u"]) * f.width, float(a["v"]) * f.height)

    def _poll_select(self, a) -> bool:
        panel = self.editor.panels["objects"]
        self.info["picked"] = panel.last_pick
        return panel.last_pick is not None or panel.scene is None

    def _start_select_id(self, a) -> None:
        self.editor.state.selection = frozenset({int(a["id"])})

    def _start_rename(self, a) -> None:
        panel = self.editor.panels["objects"]
        panel.new_name.text_value = a["name"]
        panel.rename_selected()

    def _start_merge(self, a) -> None:
        if "ids" in a:
            self.editor.state.selection = frozenset(int(i) for i in a["ids"])
        self.editor.panels["objects"].merge_selected()
        self.info["selection"] = sorted(self.editor.state.selection)

    def _start_split(self, a) -> None:
        self.editor.panels["objects"].split_selected()
        self.info["selection"] = sorted(self.editor.state.selection)

    # ------------------------------------------------------------------ export, misc
    def _start_export(self, a) -> None:
        panel = self.editor.panels["export"]
        panel.last_path = None
        if "width" in a:
            panel.video_width = int(a["width"])
        if a["what"] == "mp4":
            panel.video_path.selected_index = 1 if a.get("along") == "saved" else 0
        self.info["handle"] = panel.export(a["what"], Path(a["path"]) if "path" in a else None)

    def _poll_export(self, a) -> bool:
        handle = self.info.get("handle")
        if handle is not None:
            status = self.editor.state.job(handle.job_id)
            if status is not None and not status.active and status.phase != "finished":
                self.info.pop("handle")
                self.info["phase"] = status.phase
                return True
        done = self.editor.panels["export"].last_path is not None
        if done:
            self.info.pop("handle", None)
            self.info["path"] = str(self.editor.panels["export"].last_path)
        return done

    def _start_save_view(self, a) -> None:
        self.info["views"] = self.editor.panels["export"].save_view()

    # ------------------------------------------------------------------ session
    def _poll_camera(self, a) -> bool:
        self.info["c2w"] = self.editor.view.current_c2w().tolist()
        self.info["look_around"] = bool(self.editor.panels["session"].look_box.checked)
        return True

    def _start_share(self, a) -> None:
        self.editor.panels["session"].share()

    def _poll_share(self, a) -> bool:
        panel = self.editor.panels["session"]
        self.info["code"] = panel.code
        return panel.code is not None or panel.role is None  # role None: it failed (a dialog)

    def _poll_wait_viewers(self, a) -> bool:
        panel = self.editor.panels["session"]
        self.info["viewers"] = panel.viewers
        return panel.viewers >= int(a.get("count", 1))

    def _start_join(self, a) -> None:
        self.editor.panels["session"].join(str(a["code"]))

    def _poll_join(self, a) -> bool:
        panel = self.editor.panels["session"]
        self.info["poses"] = panel.poses_shown
        return panel.poses_shown > 0 or panel.role is None

    def _start_look_around(self, a) -> None:
        self.editor.panels["session"].set_look_around(bool(a.get("free", True)))

    def _start_stop_session(self, a) -> None:
        self.editor.panels["session"].stop()

    def _poll_stop_session(self, a) -> bool:
        return self.editor.panels["session"].role is None

    def _start_language(self, a) -> None:
        self.editor.set_language(a["lang"])

    def _start_open(self, a) -> None:
        self.editor.panels["project"].open(Path(a["path"]))

    def _start_quit(self, a) -> None:
        self.editor.quit(int(a.get("code", 0)))
