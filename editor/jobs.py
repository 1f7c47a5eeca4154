"""Long work in worker threads: progress, ETA, pause, cancel, errors — delivered through a bridge.

Thread model (Open3D GUI examples' model/view/controller split):
- a job function ``fn(ctx: JobContext) -> result`` runs in its own worker thread and never touches
  the editor state or any widget; it reports with ``ctx.progress(done, total, message)``;
- every report becomes a small immutable :data:`JobEvent` value handed to ``Bridge.post`` as a
  closure; the bridge runs it on the main thread (the UI implements it with
  ``gui.Application.instance.post_to_main_thread(window, fn)``, tests and the CLI with
  :class:`QueueBridge`), where the runner's ``on_event`` applies it (to ``EditorState.jobs``);
- events of one job arrive in the order they were posted (both bridges are FIFO):
  JobStarted, JobProgress*, JobPaused*, then exactly one of JobFinished / JobCancelled / JobFailed.

Cancel is a token (``threading.Event``), not a shared flag: ``handle.cancel()`` sets it and
``ctx.progress`` / ``ctx.check_cancelled`` raise :class:`Cancelled` at the worker's next report,
so a job stops within one progress step. Pause blocks the worker inside its next report until
resumed or cancelled (no sleep-polling: it waits on an Event).

Errors: a :class:`~cloudstudio.io.errors.UserError` raised by the job keeps its what/fix; any other
exception is a bug and becomes a JobError whose what/fix come from the locale (the traceback goes
in ``detail`` for the log, never in the dialog).

ETA: elapsed × remaining / done since the job's first report with done > 0 (linear; stages here
run at a steady rate once started, and the start-up time before the first step is excluded).
A report with a different ``total`` starts a new stage (ingest: frames, then matched pairs, ...):
the estimate restarts from it, since one stage's rate says nothing about the next's.
Priority: ``JobRunner(nice=N)`` runs its jobs N below the caller (:func:`lower_thread_priority`,
before the job creates any thread of its own, so the OpenMP team torch starts for it inherits the
value). The editor leaves it at 0: its worker threads share the GUI's GIL, and a low-priority
thread holding the GIL without CPU stalls the main loop (measured, see nerf.train_process).

Times in seconds from an injected monotonic clock. Progress posts are throttled to one per
``min_interval_s`` (default 0.05 s: a training loop reports every step, the window needs ~20 Hz),
except the first, the last (done >= total) and any whose message changed.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol

from cloudstudio.editor import i18n
from cloudstudio.io.errors import UserError


def lower_thread_priority(nice: int) -> bool:
    """Raise the calling thread's nice value by ``nice`` (Linux: per thread; threads it creates
    later inherit it). Never raises: False where the OS does not support it. Any thread."""
    import os
    if nice <= 0 or not hasattr(os, "setpriority"):
        return False
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
    except (OSError, AttributeError):
        return False
    return True


class Bridge(Protocol):
    """Hands a closure to the main thread. ``post`` may be called from any thread."""

    def post(self, fn: Callable[[], None]) -> None: ...


class QueueBridge:
    """A Bridge for tests and headless use: closures wait in a FIFO until the owner runs them.

    Thread affinity: ``post`` from any thread; ``run_pending`` / ``run_until`` from the thread
    that plays "main" (the one that owns the EditorState).
    """

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()

    def post(self, fn: Callable[[], None]) -> None:
        self._queue.put(fn)

    def run_pending(self) -> int:
        """Run every closure queued so far; return how many ran."""
        count = 0
        while True:
            try:
                fn = self._queue.get_nowait()
            except queue.Empty:
                return count
            fn()
            count += 1

    def run_until(self, predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
        """Run closures as they arrive until `predicate()` holds; TimeoutError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"condition not reached within {timeout_s} s")
            try:
                self._queue.get(timeout=left)()
            except queue.Empty:
                continue


# --------------------------------------------------------------------------- values
@dataclass(frozen=True)
class Progress:
    """done/total in the job's own units (frames, steps); total None when unknown; eta_s None
    until it can be estimated."""

    done: float = 0.0
    total: float | None = None
    message: str = ""
    eta_s: float | None = None

    @property
    def fraction(self) -> float | None:
        if not self.total:
            return None
        return min(max(self.done / self.total, 0.0), 1.0)


@dataclass(frozen=True)
class JobError:
    """What the error dialog shows: what happened, what to do; `detail` (traceback) is for the log."""

    what: str
    fix: str
    internal: bool = False
    detail: str = ""


@dataclass(frozen=True)
class JobStarted:
    job_id: int
    title: str


@dataclass(frozen=True)
class JobProgress:
    job_id: int
    progress: Progress


@dataclass(frozen=True)
class JobPaused:
    """The worker is now blocked in a report (paused=True) or running again (False)."""

    job_id: int
    paused: bool


@dataclass(frozen=True)
class JobFinished:
    job_id: int
    result: Any = None


@dataclass(frozen=True)
class JobCancelled:
    job_id: int


@dataclass(frozen=True)
class JobFailed:
    job_id: int
    error: JobError


JobEvent = JobStarted | JobProgress | JobPaused | JobFinished | JobCancelled | JobFailed
PHASES = ("running", "paused", "finished", "cancelled", "failed")


@dataclass(frozen=True)
class JobStatus:
    """One row of the jobs list the UI shows (a value kept in EditorState.jobs)."""

    job_id: int
    title: str
    phase: str = "running"
    progress: Progress = Progress()
    error: JobError | None = None
    result: Any = None

    @property
    def active(self) -> bool:
        return self.phase in ("running", "paused")


def apply_event(statuses: tuple[JobStatus, ...], event: JobEvent) -> tuple[JobStatus, ...]:
    """Pure reducer: the jobs list after `event` (events for unknown jobs are ignored)."""
    if isinstance(event, JobStarted):
        return statuses + (JobStatus(event.job_id, event.title),)
    changes: dict[str, Any]
    if isinstance(event, JobProgress):
        changes = {"progress": event.progress}
    elif isinstance(event, JobPaused):
        changes = {"phase": "paused" if event.paused else "running"}
    elif isinstance(event, JobFinished):
        changes = {"phase": "finished", "result": event.result}
    elif isinstance(event, JobCancelled):
        changes = {"phase": "cancelled"}
    elif isinstance(event, JobFailed):
        changes = {"phase": "failed", "error": event.error}
    else:
        raise TypeError(f"not a job event: {event!r}")
    return tuple(replace(s, **changes) if s.job_id == event.job_id else s for s in statuses)


def without(statuses: tuple[JobStatus, ...], job_id: int) -> tuple[JobStatus, ...]:
    """The jobs list with `job_id` dismissed (the user closed its finished row)."""
    return tuple(s for s in statuses if s.job_id != job_id)


def error_from_exception(exc: BaseException, title: str, language: str = i18n.DEFAULT_LANGUAGE) -> JobError:
    """A UserError keeps its own what/fix; anything else is reported as an internal error."""
    detail = "".join(traceback.format_exception(exc))
    if isinstance(exc, UserError):
        return JobError(exc.what, exc.fix, internal=False, detail=detail)
    tr = i18n.translator(language)
    return JobError(tr("job.error.internal", title=title, error=f"{type(exc).__name__}: {exc}"),
                    tr("job.error.internal_fix"), internal=True, detail=detail)


class Cancelled(Exception):
    """Raised inside a worker by its next report once the job's cancel token is set."""


# --------------------------------------------------------------------------- worker side
class JobContext:
    """What a job function gets. Every method runs on the job's worker thread."""

    def __init__(self, job_id: int, post: Callable[[JobEvent], None], cancel: threading.Event,
                 running: threading.Event, clock: Callable[[], float], min_interval_s: float) -> None:
        self.job_id = job_id
        self.cancel_token = cancel
        self._post = post
        self._running = running  # set = may run; cleared = paused
        self._clock = clock
        self._min_interval_s = min_interval_s
        self._t_first: float | None = None  # clock at the first report with done > 0
        self._done_first = 0.0
        self._last_post: float | None = None
        self._last_message: str | None = None
        self._total: float | None = None  # total of the current stage (ETA restarts on change)

    @property
    def cancelled(self) -> bool:
        return self.cancel_token.is_set()

    @property
    def pause_requested(self) -> bool:
        """True once the job was paused (the next progress report will block until resumed);
        a job driving another process tells it to pause first (editor.ui.training)."""
        return not self._running.is_set() and not self.cancel_token.is_set()

    def check_cancelled(self) -> None:
        """Raise Cancelled if the job was cancelled; block here while it is paused."""
        if not self._running.is_set() and not self.cancel_token.is_set():
            self._post(JobPaused(self.job_id, True))
            self._running.wait()  # resume() and cancel() both set it
            if not self.cancel_token.is_set():
                self._post(JobPaused(self.job_id, False))
        if self.cancel_token.is_set():
            raise Cancelled()

    def progress(self, done: float, total: float | None = None, message: str = "") -> None:
        """Report progress (throttled, see module docstring); raises Cancelled once cancelled."""
        self.check_cancelled()
        now = self._clock()
        if total != self._total:
            self._total, self._t_first = total, None
        if done > 0 and self._t_first is None:
            self._t_first, self._done_first = now, done
        last = total is not None and done >= total
        due = (self._last_post is None or last or message != self._last_message
               or now - self._last_post >= self._min_interval_s)
        if not due:
            return
        self._last_post, self._last_message = now, message
        self._post(JobProgress(self.job_id, Progress(done, total, message, self._eta(now, done, total))))

    def _eta(self, now: float, done: float, total: float | None) -> float | None:
        if total is None or self._t_first is None:
            return None
        if done >= total:
            return 0.0
        rate_done = done - self._done_first
        if rate_done <= 0:
            return None
        return (now - self._t_first) * (total - done) / rate_done


@dataclass
class JobHandle:
    """The main thread's grip on a running job. Methods may be called from any thread."""

    job_id: int
    title: str
    thread: threading.Thread
    cancel_token: threading.Event
    _running: threading.Event

    def cancel(self) -> None:
        self.cancel_token.set()
        self._running.set()  # a paused worker must wake up to notice

    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait for the worker thread; True when it has ended."""
        self.thread.join(timeout_s)
        return not self.thread.is_alive()


class JobRunner:
    """Starts jobs in worker threads and routes their events through the bridge to `on_event`.

    `on_event(event)` always runs on the main thread (inside a closure the bridge runs), so it may
    update the EditorState. `start` and `cancel_all` are called on the main thread.
    """

    def __init__(self, bridge: Bridge, on_event: Callable[[JobEvent], None], *,
                 clock: Callable[[], float] = time.monotonic, min_interval_s: float = 0.05,
                 language: str = i18n.DEFAULT_LANGUAGE, nice: int = 0) -> None:
        self._bridge = bridge
        self._nice = nice
        self._on_event = on_event
        self._clock = clock
        self._min_interval_s = min_interval_s
        self.language = language
        self._ids = itertools.count(1)
        self._handles: dict[int, JobHandle] = {}

    def _post(self, event: JobEvent) -> None:
        self._bridge.post(lambda: self._on_event(event))

    def start(self, title: str, fn: Callable[[JobContext], Any]) -> JobHandle:
        """Run ``fn(ctx)`` in a new worker thread; its return value arrives in JobFinished."""
        job_id = next(self._ids)
        cancel, running = threading.Event(), threading.Event()
        running.set()
        ctx = JobContext(job_id, self._post, cancel, running, self._clock, self._min_interval_s)
        # daemon: a stuck worker must not keep the process alive after the window closed; the
        # UI cancels and joins jobs on close before that matters.
        thread = threading.Thread(target=self._work, args=(ctx, title, fn), daemon=True,
                                  name=f"job-{job_id}")
        handle = JobHandle(job_id, title, thread, cancel, running)
        self._handles[job_id] = handle
        self._post(JobStarted(job_id, title))  # posted before the thread exists: always first
        thread.start()
        return handle

    def _work(self, ctx: JobContext, title: str, fn: Callable[[JobContext], Any]) -> None:
        """Runs on the worker thread."""
        lower_thread_priority(self._nice)
        try:
            result = fn(ctx)
        except Cancelled:
            self._post(JobCancelled(ctx.job_id))
        except Exception as exc:  # noqa: BLE001 - every failure must reach the user as a dialog
            if ctx.cancelled:  # e.g. the job broke while unwinding a cancel: still a cancel
                self._post(JobCancelled(ctx.job_id))
            else:
                self._post(JobFailed(ctx.job_id, error_from_exception(exc, title, self.language)))
        else:
            self._post(JobFinished(ctx.job_id, result))

    def handle(self, job_id: int) -> JobHandle | None:
        return self._handles.get(job_id)

    def cancel_all(self, join_timeout_s: float | None = None) -> bool:
        """Cancel every job (window closing); with a timeout, wait; True when all have ended."""
        for h in self._handles.values():
            h.cancel()
        if join_timeout_s is None:
            return all(not h.thread.is_alive() for h in self._handles.values())
        deadline = time.monotonic() + join_timeout_s
        return all(h.join(max(0.0, deadline - time.monotonic())) for h in self._handles.values())
