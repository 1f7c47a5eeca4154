"""Jobs: progress through the bridge in order, cancel, pause, errors, and main-thread delivery."""

from __future__ import annotations

import threading

import pytest
from cloudstudio.editor.jobs import (
    JobCancelled,
    JobContext,
    JobError,
    JobFailed,
    JobFinished,
    JobPaused,
    JobProgress,
    JobRunner,
    JobStarted,
    Progress,
    QueueBridge,
    error_from_exception,
)
from cloudstudio.editor.state import EditorState
from cloudstudio.io.errors import InputError


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def run(fn, *, clock=None, min_interval_s: float = 0.0, timeout_s: float = 5.0):
    """Run one job to its end, applying events on this (main) thread; returns the events."""
    bridge, events = QueueBridge(), []
    runner = JobRunner(bridge, events.append, clock=clock or FakeClock(), min_interval_s=min_interval_s)
    handle = runner.start("Test job", fn)
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished | JobCancelled | JobFailed),
                     timeout_s)
    assert handle.join(timeout_s)
    return events, handle


def test_progress_delivered_in_order_with_eta() -> None:
    clock = FakeClock()

    def job(ctx: JobContext) -> str:
        for i in range(5):
            clock.t += 2.0               # each step takes 2 s of the fake clock
            ctx.progress(i + 1, 5, f"frame {i + 1}")
        return "done"

    events, h = run(job, clock=clock)
    j = h.job_id
    # ETA: first report at done=1 (t=102) starts the estimate; at done=3 (t=106):
    # (106-102) s * (5-3) / (3-1) = 4 s; at done=5: 0.
    assert events == [
        JobStarted(j, "Test job"),
        JobProgress(j, Progress(1, 5, "frame 1", None)),
        JobProgress(j, Progress(2, 5, "frame 2", 2.0 * 3 / 1)),
        JobProgress(j, Progress(3, 5, "frame 3", 4.0 * 2 / 2)),
        JobProgress(j, Progress(4, 5, "frame 4", 6.0 * 1 / 3)),
        JobProgress(j, Progress(5, 5, "frame 5", 0.0)),
        JobFinished(j, "done"),
    ]


def test_progress_throttled_but_first_last_and_new_messages_pass() -> None:
    clock = FakeClock()

    def job(ctx: JobContext) -> None:
        for i in range(1, 101):
            clock.t += 1 / 64            # steps of 1/64 s (exact in binary); posts >= 1/16 s apart
            ctx.progress(i, 100, "training" if i < 90 else "saving")

    events, _ = run(job, clock=clock, min_interval_s=1 / 16)
    done = [e.progress.done for e in events if isinstance(e, JobProgress)]
    # 1 (first), then every 4th step: 5, 9, ..., 89; 90 (message changed), 94, 98; 100 (last).
    assert done == [*range(1, 90, 4), 90, 94, 98, 100]


def test_cancel_stops_job_at_next_progress_call() -> None:
    started, steps = threading.Event(), []
    proceed = threading.Event()

    def job(ctx: JobContext) -> None:
        ctx.progress(0, 10, "start")
        started.set()
        proceed.wait(5)
        for i in range(1, 11):
            steps.append(i)
            ctx.progress(i, 10)          # raises Cancelled at the first call after cancel()

    bridge, events = QueueBridge(), []
    runner = JobRunner(bridge, events.append, clock=FakeClock(), min_interval_s=0.0)
    handle = runner.start("Cancel me", job)
    assert started.wait(5)
    handle.cancel()
    proceed.set()
    bridge.run_until(lambda: bool(events) and isinstance(events[-1], JobCancelled))
    assert handle.join(5)
    assert steps == [1]                  # exactly one step ran after the cancel
    assert [type(e) for e in events] == [JobStarted, JobProgress, JobCancelled]


def test_pause_blocks_in_report_then_resume_and_cancel_while_paused() -> None:
    bridge, events = QueueBridge(), []
    runner = JobRunner(bridge, events.append, clock=FakeClock(), min_interval_s=0.0)
    gate = threading.Event()

    def job(ctx: JobContext) -> int:
        gate.wait(5)
        n = 0
        while True:
            n += 1
            ctx.progress(n, None, "")
            if n == 3:
                return n

    h = runner.start("Pausable", job)
    h.pause()
    gate.set()
    bridge.run_until(lambda: any(isinstance(e, JobPaused) for e in events))
    assert [type(e) for e in events] == [JobStarted, JobPaused]   # blocked before step 1's post
    h.resume()
    bridge.run_until(lambda: isinstance(events[-1], JobFinished))
    assert events[1:] == [JobPaused(h.job_id, True), JobPaused(h.job_id, False),
                          JobProgress(h.job_id, Progress(1)), JobProgress(h.job_id, Progress(2)),
                          JobProgress(h.job_id, Progress(3)), JobFinished(h.job_id, 3)]

    events.clear()
    h2 = runner.start("Paused then cancelled", lambda ctx: ctx.progress(1) or "never")
    h2.pause()  # may land before or after the report; either way cancel must end it promptly
    h2.cancel()
    bridge.run_until(lambda: events and isinstance(events[-1], JobCancelled | JobFinished))
    assert h2.join(5)


def test_user_error_keeps_what_and_fix() -> None:
    def job(ctx: JobContext) -> None:
        ctx.progress(1, 2)
        raise InputError("The video 'a.mp4' cannot be decoded.", "Convert it to MP4 (H.264).")

    events, _ = run(job)
    failed = events[-1]
    assert isinstance(failed, JobFailed) and not failed.error.internal
    assert (failed.error.what, failed.error.fix) == ("The video 'a.mp4' cannot be decoded.",
                                                     "Convert it to MP4 (H.264).")
    assert "InputError" in failed.error.detail   # traceback kept for the log
    assert [type(e) for e in events] == [JobStarted, JobProgress, JobFailed]


def test_internal_error_becomes_localised_message() -> None:
    def job(ctx: JobContext) -> None:
        raise ZeroDivisionError("division by zero")

    events, _ = run(job)
    err = events[-1].error
    assert err == JobError(
        "Test job stopped because of an internal error: ZeroDivisionError: division by zero",
        "Open the log (Help → Open log) and report the problem with the log attached.",
        internal=True, detail=err.detail)
    es = error_from_exception(KeyError("k"), "Entrenando", "es")
    assert es.what == "Entrenando se detuvo por un error interno: KeyError: 'k'"


def test_state_is_only_touched_on_the_main_thread() -> None:
    # The runner's on_event updates the EditorState; a subscriber checks the thread of every
    # delivery. The state itself also refuses foreign threads, so a leak would fail twice.
    main = threading.get_ident()
    state, bridge = EditorState(), QueueBridge()
    threads: list[int] = []
    state.subscribe("jobs", lambda e: threads.append(threading.get_ident()))
    worker_ids: list[int] = []

    def job(ctx: JobContext) -> None:
        worker_ids.append(threading.get_ident())
        for i in range(1, 4):
            ctx.progress(i, 3)

    runner = JobRunner(bridge, state.apply_job_event, min_interval_s=0.0)
    h = runner.start("Threads", job)
    bridge.run_until(lambda: state.job(h.job_id) is not None and not state.job(h.job_id).active)
    assert worker_ids and worker_ids[0] != main
    assert len(threads) == 5 and set(threads) == {main}   # started, 3 progress, finished
    assert state.job(h.job_id).phase == "finished"


def test_worker_writing_state_directly_is_refused() -> None:
    state, bridge = EditorState(), QueueBridge()

    def bad_job(ctx: JobContext) -> None:
        state.selection = {1}

    events: list[object] = []
    runner = JobRunner(bridge, events.append)
    runner.start("Bad", bad_job)
    bridge.run_until(lambda: events and isinstance(events[-1], JobFailed))
    assert "RuntimeError" in events[-1].error.what and state.selection == frozenset()


def test_cancel_all_on_close_and_queue_bridge_timeout() -> None:
    bridge, events = QueueBridge(), []
    runner = JobRunner(bridge, events.append, min_interval_s=0.0)
    forever = threading.Event()

    def job(ctx: JobContext) -> None:
        while not forever.wait(0.005):   # a job that reports in a loop until cancelled
            ctx.check_cancelled()

    runner.start("A", job)
    runner.start("B", job)
    assert runner.cancel_all(join_timeout_s=5)
    assert bridge.run_pending() == 4
    assert sorted(type(e).__name__ for e in events) == ["JobCancelled"] * 2 + ["JobStarted"] * 2
    with pytest.raises(TimeoutError):
        bridge.run_until(lambda: False, timeout_s=0.05)


def test_progress_fraction() -> None:
    assert Progress(3, 4).fraction == 0.75
    assert Progress(3, None).fraction is None and Progress(9, 4).fraction == 1.0


def test_eta_restarts_when_the_stage_total_changes() -> None:
    clock = FakeClock()

    def job(ctx: JobContext) -> None:
        for i in range(1, 4):              # stage 1: 3 frames, 10 s each
            clock.t += 10.0
            ctx.progress(i, 3, "frames")
        for i in range(1, 4):              # stage 2: 100 pairs, 1 s each
            clock.t += 1.0
            ctx.progress(i * 10, 100, "pairs")

    events, _ = run(job, clock=clock)
    etas = [(e.progress.done, e.progress.total, e.progress.eta_s) for e in events if isinstance(e, JobProgress)]
    # stage 2's estimate uses its own rate only: at done=20, (1 s) * (100-20) / (20-10) = 8 s;
    # carrying stage 1's 10 s/frame over would give minutes.
    assert etas[3] == (10, 100, None)
    assert etas[4] == (20, 100, 1.0 * 80 / 10)
    assert etas[5] == (30, 100, 2.0 * 70 / 20)


def test_lower_thread_priority_lowers_only_the_calling_thread_and_its_children() -> None:
    import os
    import threading

    from cloudstudio.editor.jobs import lower_thread_priority
    main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen = {}

    def worker() -> None:
        seen["ok"] = lower_thread_priority(5)
        seen["self"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        child = threading.Thread(target=lambda: seen.update(
            child=os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))
        child.start()
        child.join()

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["ok"] and seen["self"] == min(19, main_nice + 5) and seen["child"] == seen["self"]
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_nice
    assert lower_thread_priority(0) is False


def test_job_runner_runs_jobs_at_the_nice_it_was_given() -> None:
    import os
    import threading

    from cloudstudio.editor.jobs import JobFinished, JobRunner, QueueBridge
    bridge, events = QueueBridge(), []
    runner = JobRunner(bridge, events.append, nice=7)
    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    handle = runner.start("nice", lambda ctx: os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
    handle.join(10)
    bridge.run_pending()
    done = [e for e in events if isinstance(e, JobFinished)]
    assert done and done[0].result == min(19, base + 7)
