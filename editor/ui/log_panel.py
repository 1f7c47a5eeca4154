"""Log panel: the last lines of PROJECT/logs/cloudstudio.log (every stage, timing and error).

Read on demand (Refresh, Help -> Open log) rather than watched, so the main loop never reads
files on its own; only the tail (TAIL_BYTES) is read. Main thread only.
"""

from __future__ import annotations

from pathlib import Path

from cloudstudio.editor.ui.widgets import Texts
from open3d.visualization import gui

TAIL_BYTES = 4096
TAIL_LINES = 14
LINE_CHARS = 60


def tail(path: Path, lines: int = TAIL_LINES, max_bytes: int = TAIL_BYTES) -> list[str]:
    """The last `lines` lines of a text file (reading at most max_bytes); [] if unreadable."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            size = fh.tell()
            fh.seek(max(0, size - max_bytes))
            data = fh.read().decode("utf-8", errors="replace")
    except OSError:
        return []
    out = data.splitlines()
    if size > max_bytes and out:
        out = out[1:]  # the first line is probably cut
    return out[-lines:]


class LogPanel:
    def __init__(self, app) -> None:
        self.app = app
        em = app.em
        self.texts = Texts(app.tr)
        self.widget = self.texts.section("panel.log.title", em, open_=False)
        self.widget.add_child(self.texts.button("panel.log.refresh", self.show))
        self.text = gui.Label("")
        self.widget.add_child(self.text)

    def show(self) -> None:
        app = self.app
        self.widget.set_is_open(True)
        if app.project is None:
            self.text.text = app.tr("panel.project.none")
        else:
            lines = tail(app.project / "logs" / "cloudstudio.log")
            self.text.text = "\n".join(l[:LINE_CHARS] for l in lines) or app.tr("panel.log.empty")
        app.window.set_needs_layout()
        app.redraw_soon()

    def project_changed(self, path) -> None:
        self.text.text = ""

    def retranslate(self, tr) -> None:
        self.texts.apply(tr)

    def tick(self) -> None:
        pass
