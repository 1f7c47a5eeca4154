"""Progressive-render state machine: exact ordered effects on a simulated clock."""

from __future__ import annotations

import pytest

from cloudstudio.editor.render_loop import (
    EVENT_TYPES,
    TABLE,
    CameraMoved,
    CancelRender,
    DropStale,
    FieldUpdated,
    Phase,
    RenderDone,
    RenderFailed,
    RenderLoop,
    RenderLoopConfig,
    ReportRenderError,
    RequestRender,
    ShowImage,
    ShowProxy,
    Tick,
    always,
    step,
)
from hypothesis import given, settings
from hypothesis import strategies as st

CFG = RenderLoopConfig(rest_ms=100, ladder=(8, 4, 2, 1))


class Driver:
    """Feeds events and records every effect, the way the UI controller will."""

    def __init__(self, loop: RenderLoop | None = None) -> None:
        self.loop = loop or RenderLoop(CFG)
        self.log: list[object] = []

    def __call__(self, *events: object) -> list[object]:
        out: list[object] = []
        for event in events:
            self.loop, effects = step(self.loop, event)
            out.extend(effects)
        self.log.extend(out)
        return out


def with_field() -> Driver:
    d = Driver()
    assert d(FieldUpdated()) == []
    return d


def test_move_rest_then_eighth_then_quarter_exact_effects() -> None:
    d = with_field()
    # t=0: start in PROXY, never moved -> counts as rested: the first tick asks for 1/8 (gen 0).
    assert d(Tick(0)) == [RequestRender(0, 0, 8)]
    # The camera moves during that render: cancel it, show the proxy, generation 0 -> 1.
    assert d(CameraMoved(10)) == [CancelRender(0, 0), ShowProxy()]
    assert d(CameraMoved(40)) == []             # still moving: gen 2, nothing to do
    assert d(Tick(100)) == []                   # 100 - 40 = 60 ms < 100 ms: not at rest
    assert d(Tick(139)) == []                   # 99 ms
    assert d(Tick(140)) == [RequestRender(2, 0, 8)]   # 100 ms still: 1/8 of generation 2
    assert d(Tick(150)) == []                   # pending: ticks do nothing
    assert d(RenderDone(2, 0, "img8")) == [ShowImage(2, 0, 8, "img8"), RequestRender(2, 1, 4)]
    assert d(RenderDone(2, 1, "img4")) == [ShowImage(2, 1, 4, "img4"), RequestRender(2, 2, 2)]
    assert d.loop.phase is Phase.RENDERING and d.loop.level == 2


def test_full_resolution_reached_then_idle() -> None:
    d = with_field()
    d(Tick(0))
    for level, div in enumerate((8, 4, 2)):
        assert d(RenderDone(0, level, div)) == [ShowImage(0, level, div, div),
                                                RequestRender(0, level + 1, div // 2)]
    assert d(RenderDone(0, 3, "full")) == [ShowImage(0, 3, 1, "full")]
    assert d.loop.phase is Phase.IDLE
    assert d(Tick(10_000), Tick(20_000)) == []   # idle stays idle: no more requests
    # Every request of the run, in order: the whole ladder once.
    assert [e for e in d.log if isinstance(e, RequestRender)] == [
        RequestRender(0, i, div) for i, div in enumerate((8, 4, 2, 1))]


def test_move_during_pending_render_cancels_it_and_result_is_stale() -> None:
    d = with_field()
    d(Tick(0), RenderDone(0, 0, "a"))           # 1/8 shown, 1/4 pending (gen 0, level 1)
    assert d(CameraMoved(500)) == [CancelRender(0, 1), ShowProxy()]
    assert d.loop.phase is Phase.PROXY and d.loop.generation == 1
    # The cancelled 1/4 arrives anyway (the worker was mid-chunk): dropped, never shown.
    assert d(RenderDone(0, 1, "late")) == [DropStale(0, 1)]
    assert d(Tick(600)) == [RequestRender(1, 0, 8)]
    # A stale result while the new ladder is pending is dropped too and changes nothing.
    before = d.loop
    assert d(RenderDone(0, 0, "older")) == [DropStale(0, 0)]
    assert d.loop == before
    assert not any(isinstance(e, ShowImage) and e.image in ("late", "older") for e in d.log)


def test_wrong_level_of_current_generation_is_dropped() -> None:
    d = with_field()
    d(Tick(0))                                   # level 0 pending
    assert d(RenderDone(0, 2, "x")) == [DropStale(0, 2)]
    assert d.loop.level == 0 and d.loop.phase is Phase.RENDERING


def test_move_from_idle_shows_proxy_without_cancel() -> None:
    d = Driver(RenderLoop(CFG, phase=Phase.IDLE, generation=5, level=3, has_field=True))
    assert d(CameraMoved(1)) == [ShowProxy()]
    assert d.loop.generation == 6


def test_no_field_no_render() -> None:
    d = Driver()
    assert d(Tick(0), Tick(1000), CameraMoved(1100), Tick(5000)) == []
    assert d(FieldUpdated(), Tick(5001)) == [RequestRender(1, 0, 8)]   # the move made gen 1


def test_field_update_rerenders_same_rung_or_full_never_blurrier() -> None:
    d = with_field()
    d(Tick(0), RenderDone(0, 0, "a"))            # level 1 pending, gen 0
    assert d(FieldUpdated()) == [CancelRender(0, 1), RequestRender(1, 1, 4)]
    d(RenderDone(1, 1, "b"), RenderDone(1, 2, "c"), RenderDone(1, 3, "d"))
    assert d.loop.phase is Phase.IDLE
    assert d(FieldUpdated()) == [RequestRender(2, 3, 1)]   # idle: straight to full, gen 2
    assert d(RenderDone(2, 3, "e")) == [ShowImage(2, 3, 1, "e")]


def test_render_failure_reports_and_stops_stale_failure_dropped() -> None:
    d = with_field()
    d(Tick(0))
    assert d(RenderFailed(0, 0, "out of memory")) == [ReportRenderError(0, 0, "out of memory")]
    assert d.loop.phase is Phase.IDLE
    assert d(Tick(99_999)) == []                 # no retry loop; the next move or update retries
    assert d(RenderFailed(0, 0, "again")) == [DropStale(0, 0)]
    assert d(CameraMoved(100_000), Tick(100_100)) == [ShowProxy(), RequestRender(1, 0, 8)]


def test_table_is_total_and_every_row_list_ends_with_always() -> None:
    for phase in Phase:
        for kind in EVENT_TYPES:
            rows = TABLE[(phase, kind)]
            assert rows[-1][0] is always, (phase, kind)
    assert len(TABLE) == len(Phase) * len(EVENT_TYPES)
    with pytest.raises(TypeError, match="not a render loop event"):
        step(RenderLoop(CFG), "tick")  # type: ignore[arg-type]


def test_bad_config_rejected() -> None:
    with pytest.raises(ValueError):
        RenderLoopConfig(rest_ms=-1)
    with pytest.raises(ValueError):
        RenderLoopConfig(ladder=())


_events = st.one_of(
    st.builds(CameraMoved, st.integers(0, 10_000)), st.builds(Tick, st.integers(0, 10_000)),
    st.just(FieldUpdated()),
    st.builds(RenderDone, st.integers(0, 8), st.integers(0, 3), st.none()),
    st.builds(RenderFailed, st.integers(0, 8), st.integers(0, 3), st.just("e")))


@settings(max_examples=200, deadline=None)
@given(st.lists(_events, max_size=40))
def test_invariants_under_any_event_sequence(events: list[object]) -> None:
    # Whatever arrives: never more than one render pending, every shown image is for the
    # generation current at that moment, and after a move nothing is pending.
    loop, pending = RenderLoop(CFG), None
    for event in events:
        gen_before = loop.generation
        loop, effects = step(loop, event)
        for e in effects:
            if isinstance(e, CancelRender):
                assert pending == (e.generation, e.level)
                pending = None
            elif isinstance(e, RequestRender):
                assert pending is None or isinstance(event, RenderDone)
                pending = (e.generation, e.level)
            elif isinstance(e, ShowImage):
                assert e.generation == gen_before == loop.generation
        if isinstance(event, RenderDone | RenderFailed) and any(
                isinstance(e, ShowImage | ReportRenderError) for e in effects) and not any(
                isinstance(e, RequestRender) for e in effects):
            pending = None
        if isinstance(event, CameraMoved):
            assert pending is None and loop.phase is Phase.PROXY
        assert (loop.phase is Phase.RENDERING) == (pending is not None)
        assert pending is None or pending == (loop.generation, loop.level)
