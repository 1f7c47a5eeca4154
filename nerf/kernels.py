"""One switch for the fast CPU paths: ``fast`` or ``reference``.

``fast`` (the default) lets each fast path run where it can take its inputs: the compiled hash
grid (nerf/hashgrid_cpp.py, for encodings built with backend "auto"), the fused sampler and
field-input kernels (nerf/raykernels.py) and oneDNN's fused Linear + ReLU in no-grad MLP heads
(nerf/fields.py run_mlp). ``reference`` runs the pure-torch code everywhere: the references the
fast paths are tested against, and the path on a machine where the fast ones are slower (the
per-machine calibration, nerf/calibrate.py, measures both and writes its choice here through
nerf/compute.py ``apply_plan``).

Process-wide: set it from the thread that starts the work, before the work starts (a trainer
worker and a render worker of one process share it). ``using(mode)`` switches it for a block.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

MODES = ("fast", "reference")
_STATE = {"mode": "fast"}


def set_mode(mode: str) -> None:
    """Choose the fast paths ("fast") or the pure-torch references ("reference")."""
    if mode not in MODES:
        raise ValueError(f"kernel mode must be one of {MODES}, got {mode!r}")
    _STATE["mode"] = mode


def mode() -> str:
    return _STATE["mode"]


def fast() -> bool:
    """True when the fast paths may run (each still checks that it can take its inputs)."""
    return _STATE["mode"] == "fast"


@contextlib.contextmanager
def using(new_mode: str) -> Iterator[None]:
    """Run a block with ``new_mode``; the previous mode comes back afterwards."""
    old = mode()
    set_mode(new_mode)
    try:
        yield
    finally:
        set_mode(old)
