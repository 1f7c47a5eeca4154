"""One worker thread that renders the radiance field for the viewport (and answers picks).

The viewport's render loop (editor.render_loop) asks for a rung; the window submits a task here.
Tasks run one at a time, in order, on this worker's thread; each has its own cancel token (an
Event) that the render API checks between ray chunks, so a camera move stops a render within one
chunk. Results and errors go back through the Bridge: ``on_done(result)`` / ``on_error(exc)`` run
on the main thread. A queue and Events, no shared flags, no polling.

Thread affinity: ``submit``, ``cancel_all`` and ``close`` from the main thread; task functions
run on the worker thread and must not touch widgets or the EditorState. ``nice``: the worker's
priority below the main thread's (editor.jobs.lower_thread_priority).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cloudstudio.editor.jobs import Bridge, lower_thread_priority


@dataclass
class _Task:
    fn: Callable[[threading.Event], Any]
    on_done: Callable[[Any], None]
    on_error: Callable[[BaseException], None]
    cancel: threading.Event = field(default_factory=threading.Event)


class FieldWorker:
    """A single render thread fed by a FIFO of tasks."""

    def __init__(self, bridge: Bridge, name: str = "field-render", nice: int = 0) -> None:
        self._bridge = bridge
        self._nice = nice
        self._queue: queue.SimpleQueue[_Task | None] = queue.SimpleQueue()
        self._live: list[_Task] = []  # queued or running, for cancel_all (main thread only)
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[[threading.Event], Any], on_done: Callable[[Any], None],
               on_error: Callable[[BaseException], None]) -> threading.Event:
        """Queue ``fn(cancel) -> result``; returns its cancel token. A result of None (the task
        noticed its cancel) is not delivered."""
        task = _Task(fn, on_done, on_error)
        with self._lock:
            self._live.append(task)
        self._queue.put(task)
        return task.cancel

    def cancel_all(self) -> None:
        """Cancel every queued and running task (a camera move)."""
        with self._lock:
            for task in self._live:
                task.cancel.set()

    def close(self, timeout_s: float = 5.0) -> bool:
        """Cancel everything, stop the thread; True when it ended within timeout_s."""
        self.cancel_all()
        self._queue.put(None)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _loop(self) -> None:
        """Runs on the worker thread."""
        lower_thread_priority(self._nice)
        while True:
            task = self._queue.get()
            if task is None:
                return
            try:
                if task.cancel.is_set():
                    continue
                try:
                    result = task.fn(task.cancel)
                except Exception as exc:  # noqa: BLE001 - reported to the user by the main thread
                    if not task.cancel.is_set():
                        self._bridge.post(lambda exc=exc, t=task: t.on_error(exc))
                    continue
                if result is not None and not task.cancel.is_set():
                    self._bridge.post(lambda r=result, t=task: t.on_done(r))
            finally:
                with self._lock:
                    if task in self._live:
                        self._live.remove(task)
