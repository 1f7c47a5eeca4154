"""The render worker: results through the bridge in order, cancel drops, errors reported."""

from __future__ import annotations

import threading

from cloudstudio.editor.jobs import QueueBridge
from cloudstudio.editor.ui.field_worker import FieldWorker


def test_results_arrive_in_order_on_the_main_thread() -> None:
    bridge, got = QueueBridge(), []
    w = FieldWorker(bridge)
    main = threading.get_ident()
    for i in range(3):
        w.submit(lambda cancel, i=i: i * 10, lambda r: got.append((r, threading.get_ident() == main)),
                 lambda e: got.append(e))
    bridge.run_until(lambda: len(got) == 3)
    assert got == [(0, True), (10, True), (20, True)]
    assert w.close()


def test_cancel_all_stops_running_and_queued_tasks() -> None:
    bridge, got = QueueBridge(), []
    w = FieldWorker(bridge)
    started, seen_cancel = threading.Event(), threading.Event()

    def slow(cancel: threading.Event):
        started.set()
        if cancel.wait(5):
            seen_cancel.set()
        return "late result"          # returned after cancel: must not be delivered

    w.submit(slow, got.append, got.append)
    w.submit(lambda c: "queued", got.append, got.append)
    assert started.wait(5)
    w.cancel_all()
    assert seen_cancel.wait(5)
    token = w.submit(lambda c: "after", got.append, got.append)   # a new task is not cancelled
    assert not token.is_set()
    bridge.run_until(lambda: got == ["after"])
    assert w.close()


def test_errors_go_to_on_error() -> None:
    bridge, errors = QueueBridge(), []

    def boom(cancel):
        raise RuntimeError("render broke")

    w = FieldWorker(bridge)
    w.submit(boom, lambda r: None, errors.append)
    bridge.run_until(lambda: errors)
    assert str(errors[0]) == "render broke"
    assert w.close()
