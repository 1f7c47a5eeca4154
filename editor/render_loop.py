"""The progressive-render state machine of the viewport (DESIGN.md section 7). Pure: no I/O,
no clock, no threads; events in, effects (immutable values) out.

While the camera moves the viewport shows the baked proxy, which Open3D redraws at display rate.
Once the camera has been still for ``rest_ms``, the machine asks for the radiance field at 1/8
of the viewport resolution, and on each result for the next rung (1/4, 1/2, full). Any camera
move cancels the pending render and goes back to the proxy. Every move bumps ``generation``; a
request carries the generation it was made for, and a result for an older one is dropped.

When the field changes (a new training checkpoint, an applied edit) and the camera is still, the
machine re-renders at the rung it is on (or at full when idle) for the new generation, without
going back to 1/8: the image on screen stays until a sharper or newer one replaces it, so
training updates never make the view blurrier. Until a field exists, only the proxy shows.

Transition table (first matching guard wins; the phase is set, then the actions run in order)::

    phase      event          guard                   -> phase      actions
    PROXY      CameraMoved    -                       -> PROXY      note_move
    PROXY      Tick           rested and has_field    -> RENDERING  request_first
    PROXY      Tick           otherwise               -> PROXY      -
    PROXY      FieldUpdated   -                       -> PROXY      mark_field
    PROXY      RenderDone     -                       -> PROXY      drop
    PROXY      RenderFailed   -                       -> PROXY      drop
    RENDERING  CameraMoved    -                       -> PROXY      cancel, show_proxy, note_move
    RENDERING  Tick           -                       -> RENDERING  -
    RENDERING  FieldUpdated   -                       -> RENDERING  cancel, new_generation, request_same
    RENDERING  RenderDone     current and not last    -> RENDERING  show, request_next
    RENDERING  RenderDone     current and last        -> IDLE       show
    RENDERING  RenderDone     otherwise (stale)       -> RENDERING  drop
    RENDERING  RenderFailed   current                 -> IDLE       report
    RENDERING  RenderFailed   otherwise (stale)       -> RENDERING  drop
    IDLE       CameraMoved    -                       -> PROXY      show_proxy, note_move
    IDLE       Tick           -                       -> IDLE       -
    IDLE       FieldUpdated   -                       -> RENDERING  new_generation, request_full
    IDLE       RenderDone     -                       -> IDLE       drop
    IDLE       RenderFailed   -                       -> IDLE       drop

Units: times are integer milliseconds of one monotonic clock owned by the caller (the UI ticks
by wall-clock time, DESIGN.md section 7). A rung is an index into ``ladder``, the resolution
divisors (8, 4, 2, 1). Thread affinity: a value; the UI drives it from the main thread and hands
RequestRender to a render job, whose result comes back through the bridge as RenderDone.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any


class Phase(enum.Enum):
    PROXY = "proxy"          # proxy showing; waiting for the camera to rest (and for a field)
    RENDERING = "rendering"  # a request for rung `level` of `generation` is pending
    IDLE = "idle"            # the last rung is showing; nothing pending


@dataclass(frozen=True)
class RenderLoopConfig:
    # 50 ms still = three display frames without a mouse event (mouse drags report at ~60 Hz).
    # bench editor measured 80 ms: 170 ms from the last move to the 1/8 image (78 ms render), over
    # the 150 ms; 50 ms leaves ~100 ms of that target for the 1/8 render.
    rest_ms: int = 50
    ladder: tuple[int, ...] = (8, 4, 2, 1)

    def __post_init__(self) -> None:
        if self.rest_ms < 0 or not self.ladder or any(d < 1 for d in self.ladder):
            raise ValueError(f"bad render loop config {self!r}")


# --------------------------------------------------------------------------- events (inputs)
@dataclass(frozen=True)
class CameraMoved:
    now_ms: int


@dataclass(frozen=True)
class Tick:
    now_ms: int


@dataclass(frozen=True)
class FieldUpdated:
    """A (new) radiance field can be rendered: first checkpoint, newer checkpoint, applied edit."""


@dataclass(frozen=True)
class RenderDone:
    generation: int
    level: int
    image: Any = None  # opaque to the machine (the UI's image object)


@dataclass(frozen=True)
class RenderFailed:
    generation: int
    level: int
    message: str


Event = CameraMoved | Tick | FieldUpdated | RenderDone | RenderFailed


# --------------------------------------------------------------------------- effects (outputs)
@dataclass(frozen=True)
class ShowProxy:
    """Hide the field image; the proxy geometry is what the viewport shows."""


@dataclass(frozen=True)
class RequestRender:
    generation: int
    level: int
    divisor: int  # render at (width // divisor, height // divisor) of the viewport


@dataclass(frozen=True)
class CancelRender:
    generation: int
    level: int


@dataclass(frozen=True)
class ShowImage:
    generation: int
    level: int
    divisor: int
    image: Any


@dataclass(frozen=True)
class DropStale:
    """A result nobody wants any more (older generation, or nothing pending); for the log."""
    generation: int
    level: int


@dataclass(frozen=True)
class ReportRenderError:
    generation: int
    level: int
    message: str


Effect = ShowProxy | RequestRender | CancelRender | ShowImage | DropStale | ReportRenderError


@dataclass(frozen=True)
class RenderLoop:
    """The machine's whole state. `level` is the pending rung (RENDERING) or the last one shown.
    `last_move_ms` None means the camera has not moved since start (counts as rested)."""

    config: RenderLoopConfig = RenderLoopConfig()
    phase: Phase = Phase.PROXY
    generation: int = 0
    level: int = 0
    last_move_ms: int | None = None
    has_field: bool = False


# --------------------------------------------------------------------------- guards
Guard = Callable[[RenderLoop, Any], bool]
Action = Callable[[RenderLoop, Any], "tuple[RenderLoop, tuple[Effect, ...]]"]


def always(loop: RenderLoop, event: Any) -> bool:
    return True


def rested_with_field(loop: RenderLoop, event: Tick) -> bool:
    return loop.has_field and (loop.last_move_ms is None
                               or event.now_ms - loop.last_move_ms >= loop.config.rest_ms)


def current(loop: RenderLoop, event: RenderDone | RenderFailed) -> bool:
    return event.generation == loop.generation and event.level == loop.level


def current_not_last(loop: RenderLoop, event: RenderDone) -> bool:
    return current(loop, event) and loop.level < len(loop.config.ladder) - 1


def current_last(loop: RenderLoop, event: RenderDone) -> bool:
    return current(loop, event) and loop.level == len(loop.config.ladder) - 1


# --------------------------------------------------------------------------- actions
def _request(loop: RenderLoop, level: int) -> tuple[RenderLoop, tuple[Effect, ...]]:
    loop = replace(loop, level=level)
    return loop, (RequestRender(loop.generation, level, loop.config.ladder[level]),)


def note_move(loop: RenderLoop, event: CameraMoved) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return replace(loop, generation=loop.generation + 1, last_move_ms=event.now_ms), ()


def new_generation(loop: RenderLoop, event: Any) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return replace(loop, generation=loop.generation + 1, has_field=True), ()


def mark_field(loop: RenderLoop, event: Any) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return replace(loop, has_field=True), ()


def request_first(loop: RenderLoop, event: Any) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return _request(loop, 0)


def request_same(loop: RenderLoop, event: Any) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return _request(loop, loop.level)


def request_next(loop: RenderLoop, event: Any) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return _request(loop, loop.level + 1)


def request_full(loop: RenderLoop, event: Any) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return _request(loop, len(loop.config.ladder) - 1)


def cancel(loop: RenderLoop, event: Any) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return loop, (CancelRender(loop.generation, loop.level),)


def show_proxy(loop: RenderLoop, event: Any) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return loop, (ShowProxy(),)


def show(loop: RenderLoop, event: RenderDone) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return loop, (ShowImage(event.generation, event.level, loop.config.ladder[event.level], event.image),)


def report(loop: RenderLoop, event: RenderFailed) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return loop, (ReportRenderError(event.generation, event.level, event.message),)


def drop(loop: RenderLoop, event: RenderDone | RenderFailed) -> tuple[RenderLoop, tuple[Effect, ...]]:
    return loop, (DropStale(event.generation, event.level),)


# --------------------------------------------------------------------------- the table
P, R, I = Phase.PROXY, Phase.RENDERING, Phase.IDLE
Row = tuple[Guard, Phase, tuple[Action, ...]]
TABLE: dict[tuple[Phase, type], tuple[Row, ...]] = {
    (P, CameraMoved): ((always, P, (note_move,)),),
    (P, Tick): ((rested_with_field, R, (request_first,)), (always, P, ())),
    (P, FieldUpdated): ((always, P, (mark_field,)),),
    (P, RenderDone): ((always, P, (drop,)),),
    (P, RenderFailed): ((always, P, (drop,)),),
    (R, CameraMoved): ((always, P, (cancel, show_proxy, note_move)),),
    (R, Tick): ((always, R, ()),),
    (R, FieldUpdated): ((always, R, (cancel, new_generation, request_same)),),
    (R, RenderDone): ((current_not_last, R, (show, request_next)), (current_last, I, (show,)),
                      (always, R, (drop,))),
    (R, RenderFailed): ((current, I, (report,)), (always, R, (drop,))),
    (I, CameraMoved): ((always, P, (show_proxy, note_move)),),
    (I, Tick): ((always, I, ()),),
    (I, FieldUpdated): ((always, R, (new_generation, request_full)),),
    (I, RenderDone): ((always, I, (drop,)),),
    (I, RenderFailed): ((always, I, (drop,)),),
}
EVENT_TYPES = (CameraMoved, Tick, FieldUpdated, RenderDone, RenderFailed)


def step(loop: RenderLoop, event: Event) -> tuple[RenderLoop, tuple[Effect, ...]]:
    """Feed one event: the next state and the effects to carry out, in order."""
    rows = TABLE.get((loop.phase, type(event)))
    if rows is None:
        raise TypeError(f"not a render loop event: {event!r}")
    for guard, phase, actions in rows:
        if guard(loop, event):
            loop = replace(loop, phase=phase)
            effects: list[Effect] = []
            for action in actions:
                loop, out = action(loop, event)
                effects.extend(out)
            return loop, tuple(effects)
    raise AssertionError("unreachable: every row list ends with an `always` guard")
