"""Ingest as an editor job: a bad source fails with what/fix, Cancel leaves no project behind."""

from __future__ import annotations

from pathlib import Path

import pytest
from cloudstudio.editor.jobs import (
    JobCancelled,
    JobFailed,
    JobFinished,
    JobProgress,
    JobRunner,
    QueueBridge,
)
from cloudstudio.editor.ui.training import ingest_job

pytestmark = pytest.mark.slow


def run_job(fn, cancel_on_progress: bool = False, timeout: float = 240):
    """Run one job on a QueueBridge; optionally press Cancel at its first progress with a total."""
    bridge, events, handles = QueueBridge(), [], []

    def on_event(e) -> None:
        events.append(e)
        if cancel_on_progress and isinstance(e, JobProgress) and e.progress.total:
            handles[0].cancel()
    handles.append(JobRunner(bridge, on_event, min_interval_s=0.0).start("ingest", fn))
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished | JobCancelled | JobFailed), timeout)
    assert handles[0].join(30)
    return events


def test_missing_source_fails_with_what_and_fix(tmp_path: Path) -> None:
    events = run_job(ingest_job(tmp_path / "nope.mp4", tmp_path / "proj"))
    err = events[-1]
    assert isinstance(err, JobFailed) and not err.error.internal
    assert "nope.mp4" in err.error.what and err.error.fix
    assert not (tmp_path / "proj").exists()


def test_cancel_during_frames_leaves_nothing(tmp_path: Path) -> None:
    from cloudstudio.io.synthetic import write_scene
    scene = write_scene(tmp_path / "room", "room-living-3", n_views=12, width=160, height=120)
    out = tmp_path / "proj"
    events = run_job(ingest_job(scene.video, out), cancel_on_progress=True)
    assert isinstance(events[-1], JobCancelled), events[-1]
    stages = {e.progress.message for e in events if isinstance(e, JobProgress)}
    assert stages <= {"stage.extract", "stage.sfm"} and "stage.extract" in stages   # locale keys
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".proj")]
