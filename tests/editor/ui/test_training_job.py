"""Training as an editor job, without a GUI: metrics, snapshots, pause, cancel saves and resumes."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from cloudstudio.editor.jobs import (
    JobCancelled,
    JobFailed,
    JobFinished,
    JobPaused,
    JobRunner,
    QueueBridge,
)
from cloudstudio.editor.ui.training import TrainSettings, train_job
from cloudstudio.nerf.train_process import ProcessSettings

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from cloudstudio.io.synthetic import write_scene
    root = tmp_path_factory.mktemp("train") / "room"
    write_scene(root, "room-living-3", n_views=6, width=48, height=36)
    return root


def test_train_pause_cancel_resume(scene: Path) -> None:
    import torch
    torch.set_num_threads(2)
    bridge, events, samples, snaps = QueueBridge(), [], [], []
    runner = JobRunner(bridge, events.append, min_interval_s=0.0)
    settings = TrainSettings(preset="cpu-fast", max_steps=40, early_stop=False, device="cpu",
                             process=ProcessSettings(snapshot_every_s=0.0, metrics_every_s=0.0))
    main = threading.get_ident()
    h = runner.start("train", train_job(scene, settings, bridge, samples.extend,
                                        lambda tm: snaps.append((tm.step, threading.get_ident() == main))))
    bridge.run_until(lambda: samples and samples[-1].step >= 3, 240)
    h.pause()
    bridge.run_until(lambda: any(isinstance(e, JobPaused) and e.paused for e in events), 60)
    paused_at = samples[-1].step
    bridge.run_pending()
    assert samples[-1].step <= paused_at + 1          # at most the step in flight finishes
    h.cancel()
    bridge.run_until(lambda: isinstance(events[-1], JobCancelled | JobFinished), 120)
    assert isinstance(events[-1], JobCancelled)
    assert [s.step for s in samples] == list(range(1, len(samples) + 1))   # every step, in order
    assert all(on_main for _, on_main in snaps) and snaps[-1][0] == samples[-1].step
    from cloudstudio.nerf import checkpoint as ckpt
    assert ckpt.has_checkpoint(scene / "model")
    stopped = samples[-1].step

    # a new job resumes from the saved checkpoint and stops at the total of 40 steps... here 2 more
    events.clear()
    samples.clear()
    more = TrainSettings(preset="cpu-fast", max_steps=stopped + 2, early_stop=False, device="cpu",
                         process=ProcessSettings(snapshot_every_s=1e9, metrics_every_s=0.0))
    runner.start("train", train_job(scene, more, bridge, samples.extend, lambda tm: None))
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished | JobCancelled), 240)
    assert isinstance(events[-1], JobFinished), events[-1]
    assert [s.step for s in samples] == [stopped + 1, stopped + 2]
    assert events[-1].result["steps"] == stopped + 2 and events[-1].result["reason"] == "max_steps"


def test_proxy_bake_matches_nerf_bake(scene: Path) -> None:
    # chunked rendering must not change the proxy: the same cloud as nerf.bake's quick cloud of
    # the views rendered the default way
    import numpy as np
    from cloudstudio.nerf.bake import render_rgbd
    from cloudstudio.nerf.proxy import bake_proxy, quick_cloud_from_views
    from cloudstudio.nerf.data import load_project_scene
    from cloudstudio.nerf.render_api import TrainedModel
    tm = TrainedModel.load(scene / "model", "cpu")       # written by the test above
    data = load_project_scene(scene)
    cams = list(zip(data.intrinsics, data.c2w))[:3]
    # (a 40-step model is nowhere opaque yet and its depth is noise: keep every pixel and voxel)
    ours = bake_proxy(tm, cams, scale=0.5, min_accumulation=0.0, min_count=1)
    ref = quick_cloud_from_views(render_rgbd(tm, cams, scale=0.5), min_accumulation=0.0, min_count=1)
    assert len(ours) == len(ref) > 0
    np.testing.assert_allclose(ours.points, ref.points, atol=1e-5)
    np.testing.assert_array_equal(ours.colors, ref.colors)


def test_a_training_process_that_dies_becomes_a_user_error(tmp_path: Path, monkeypatch) -> None:
    import subprocess
    import sys

    from cloudstudio.nerf import train_process
    (tmp_path / "p").mkdir()

    def start(project, config_json, log_path, *a, **k):  # a process that dies at once (a crash)
        proc = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(3)"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        return train_process.TrainProcess(proc, Path(log_path))
    monkeypatch.setattr(train_process.TrainProcess, "start", staticmethod(start))
    bridge, events = QueueBridge(), []
    runner = JobRunner(bridge, events.append, min_interval_s=0.0)
    runner.start("train", train_job(tmp_path / "p", TrainSettings(device="cpu"), bridge, lambda s: None,
                                    lambda tm: None))
    bridge.run_until(lambda: events and isinstance(events[-1], JobFailed | JobFinished | JobCancelled), 60)
    assert isinstance(events[-1], JobFailed)
    assert "exit code 3" in events[-1].error.what and "train-process.log" in events[-1].error.fix


def test_label_job_labels_in_a_child_process_and_cancel_keeps_the_old_labels(scene: Path, caplog) -> None:
    # the scene's 40-step model (the first test) is a poor field: labelling must still finish
    # cleanly (an empty or nearly empty scene), through the child process, with progress
    import json
    import logging

    caplog.set_level(logging.INFO, logger="cloudstudio.editor.ui.training")

    from cloudstudio.editor.jobs import JobProgress
    from cloudstudio.editor.ui.training import label_job
    bridge, events = QueueBridge(), []
    runner = JobRunner(bridge, events.append, min_interval_s=0.0)
    runner.start("label", label_job(scene))
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished | JobCancelled | JobFailed), 240)
    assert isinstance(events[-1], JobFinished), events[-1]
    labels = events[-1].result
    assert labels == scene / "labels" and (labels / "segments.json").is_file()
    assert any(isinstance(e, JobProgress) and e.progress.total for e in events)
    # the default decides from the cameras and the points: the synthetic room is a room
    assert "as room: the cameras look at one point, but" in caplog.text
    # the choice beside the button: one object, by the object-centred method
    events.clear()
    runner.start("label", label_job(scene, "object"))
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished | JobCancelled | JobFailed), 240)
    assert isinstance(events[-1], JobFinished), events[-1]
    assert "as object: --kind object" in caplog.text
    events.clear()
    runner.start("label", label_job(scene))
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished | JobCancelled | JobFailed), 240)
    before = (labels / "segments.json").read_bytes()
    json.loads(before)
    events.clear()
    h = runner.start("label", label_job(scene))
    h.cancel()
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished | JobCancelled | JobFailed), 240)
    assert isinstance(events[-1], JobCancelled | JobFinished)
    assert (labels / "segments.json").read_bytes() == before or isinstance(events[-1], JobFinished)
