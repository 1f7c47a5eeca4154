"""Small GUI helpers shared by the panels: translatable widgets and numpy -> Open3D images.

``Texts`` remembers which widget shows which locale key, so a language switch re-labels every
widget in place (Open3D widgets cannot be removed and rebuilt cheaply; their text can be set).
Thread affinity: main thread only.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import open3d as o3d
from open3d.visualization import gui


def displayable(text: str) -> str:
    """Open3D's bundled font has no glyph for some typographic characters (an ellipsis shows as
    '?', seen in a screenshot): use ASCII stand-ins on screen; the catalogues keep the real ones."""
    return text.replace("\u2026", "...").replace("\u2014", "-").replace("\u2192", "->")


class Texts:
    """Widgets created through it are re-labelled by :meth:`apply` (a language switch)."""

    def __init__(self, tr: Callable[..., str]) -> None:
        self.tr = tr
        self._items: list[tuple[Callable[[str], None], str, dict[str, Any]]] = []

    def bind(self, setter: Callable[[str], None], key: str, **params: Any) -> None:
        self._items.append((setter, key, params))
        setter(displayable(self.tr(key, **params)))

    def label(self, key: str, **params: Any) -> gui.Label:
        w = gui.Label("")
        self.bind(lambda t: setattr(w, "text", t), key, **params)
        return w

    def button(self, key: str, on_click: Callable[[], None] | None = None) -> gui.Button:
        w = gui.Button("")
        self.bind(lambda t: setattr(w, "text", t), key)
        if on_click is not None:
            w.set_on_clicked(on_click)
        return w

    def section(self, key: str, em: float, open_: bool = True) -> gui.CollapsableVert:
        w = gui.CollapsableVert("", 0.25 * em, gui.Margins(em, 0, 0, 0))
        self.bind(w.set_text, key)
        w.set_is_open(open_)
        return w

    def apply(self, tr: Callable[..., str]) -> None:
        self.tr = tr
        for setter, key, params in self._items:
            setter(displayable(tr(key, **params)))


def o3d_image(rgb: np.ndarray) -> o3d.geometry.Image:
    """(H, W, 3) uint8 -> open3d Image (contiguous copy)."""
    return o3d.geometry.Image(np.ascontiguousarray(rgb, dtype=np.uint8))


def duration(seconds: float | None, tr: Callable[..., str]) -> str:
    """'about 3 min 20 s left' style text for an ETA (locale keys duration.*)."""
    if seconds is None:
        return tr("job.eta_unknown")
    s = round(seconds)
    if s >= 3600:
        text = tr("duration.hours", h=s // 3600, m=(s % 3600) // 60)
    elif s >= 60:
        text = tr("duration.minutes", m=s // 60, s=s % 60)
    else:
        text = tr("duration.seconds", s=s)
    return tr("job.eta", eta=text)
