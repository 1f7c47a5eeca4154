"""Terminal progress bars for the CLI: progress(stage, done, total) -> one tqdm bar per stage.

The pipeline's stages report ``progress(stage, done, total)``; a stage named "kind:Label" shows
"Label", a bare one its entry in LABELS. Bars go to stderr. Thread affinity: the main thread only
(tqdm is not shared between threads here). tqdm is imported on the first bar, so importing this
module costs nothing.
"""

from __future__ import annotations

import sys

LABELS = {"capture": "Extracting frames", "features": "Finding features",
          "matching": "Matching frames", "mapping": "Finding camera positions",
          "render": "Rendering the demo room"}
UNITS = {"matching": "pair", "render": "view", "fuse": "step", "write": "step"}


class StageBars:
    """Callable progress sink; ``close()`` ends the current bar."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.stage: str | None = None
        self.bar = None

    def _unit(self, stage: str) -> str:
        if stage == "render":  # the demo room's frames
            return "frame"
        return UNITS.get(stage.split(":", 1)[0], "frame")

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm
        if stage != self.stage:
            self.close()
            self.stage = stage
            label = stage.split(":", 1)[1] if ":" in stage else LABELS.get(stage, stage)
            self.bar = tqdm(total=total, desc=label, unit=self._unit(stage), file=sys.stderr,
                            dynamic_ncols=True, leave=True)
        if self.bar is not None:
            self.bar.total = total
            self.bar.n = done
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
