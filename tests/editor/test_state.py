"""EditorState: exact ordered event logs, no event for a no-op, thread ownership."""

from __future__ import annotations

import threading

import pytest

from cloudstudio.editor.commands import DeleteObject, EditStack
from cloudstudio.editor.jobs import JobFinished, JobProgress, JobStarted, Progress
from cloudstudio.editor.state import FIELDS, CameraView, Changed, EditorState
from cloudstudio.io.project import Project


class Recorder:
    def __init__(self) -> None:
        self.events: list[Changed] = []

    def __call__(self, event: Changed) -> None:
        self.events.append(event)

    def fields(self) -> list[str]:
        return [e.field for e in self.events]


def moved(x: float) -> CameraView:
    return CameraView.from_matrix([[1, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def test_one_event_per_field_in_order() -> None:
    s = EditorState()
    everything, cams = Recorder(), Recorder()
    s.subscribe(None, everything)
    s.subscribe("camera", cams)
    cam = moved(1.5)
    s.camera = cam
    s.selection = {4, 2}
    s.language = "es"
    s.preset = "big"
    s.edits = s.edits.do(DeleteObject(4))
    assert everything.events == [
        Changed("camera", CameraView(), cam),
        Changed("selection", frozenset(), frozenset({2, 4})),
        Changed("language", "en", "es"),
        Changed("preset", "cpu-fast", "big"),
        Changed("edits", EditStack(), EditStack((DeleteObject(4),))),
    ]
    assert cams.events == [Changed("camera", CameraView(), cam)]


def test_setting_a_value_to_itself_emits_nothing() -> None:
    s = EditorState(language="es")
    rec = Recorder()
    s.subscribe(None, rec)
    s.language = "es"
    s.selection = []                    # == frozenset()
    s.camera = CameraView()             # equal value, different object
    s.edits = EditStack()
    s.project = None
    s.selection = [1, 1, 2]
    s.selection = {2, 1}                # same set, other order
    assert rec.events == [Changed("selection", frozenset(), frozenset({1, 2}))]


def test_project_compares_by_identity(tmp_path) -> None:
    p = Project.create(tmp_path / "a")
    same_contents = Project(root=p.root, doc=dict(p.doc))
    s = EditorState()
    rec = Recorder()
    s.subscribe("project", rec)
    s.project = p
    s.project = p
    s.project = same_contents           # equal dataclass, but another open document
    assert [(e.old, e.new) for e in rec.events] == [(None, p), (p, same_contents)]
    p.close_log()


def test_nested_assignment_is_queued_not_reentrant() -> None:
    s = EditorState()
    log: list[str] = []

    def on_language(e: Changed) -> None:
        log.append(f"A:{e.field}")
        s.selection = set()             # a view clears the selection when the language changes
        s.selection = {1}
        log.append("A:end")

    s.subscribe("language", on_language)
    s.subscribe(None, lambda e: log.append(f"all:{e.field}={sorted(e.new) if e.field == 'selection' else e.new}"))
    s.language = "es"
    # The selection change is delivered after the language event reached every subscriber.
    assert log == ["A:language", "A:end", "all:language=es", "all:selection=[1]"]


def test_unsubscribe_and_unknown_field() -> None:
    s = EditorState()
    rec = Recorder()
    off = s.subscribe("preset", rec)
    s.preset = "big"
    off()
    off()                               # idempotent
    s.preset = "nerfacto"
    assert rec.fields() == ["preset"]
    with pytest.raises(KeyError, match="no state field 'zoom'"):
        s.subscribe("zoom", rec)
    with pytest.raises(KeyError):
        s.update(zoom=2)


def test_invalid_values_rejected_without_event() -> None:
    s = EditorState()
    rec = Recorder()
    s.subscribe(None, rec)
    with pytest.raises(ValueError, match="unknown preset"):
        s.preset = "turbo"
    with pytest.raises(ValueError, match="unknown language"):
        s.language = "fr"
    with pytest.raises(TypeError):
        s.selection = {"sofa"}
    with pytest.raises(TypeError):
        s.edits = []
    with pytest.raises(TypeError):
        s.project = "/some/folder"
    with pytest.raises(ValueError, match="last row"):
        CameraView((1.0,) * 16)
    assert rec.events == [] and s.preset == "cpu-fast" and s.language == "en"


def test_subscriber_error_propagates_and_state_stays_usable() -> None:
    s = EditorState()

    def broken(e: Changed) -> None:
        raise RuntimeError("view bug")

    off = s.subscribe("preset", broken)
    with pytest.raises(RuntimeError, match="view bug"):
        s.preset = "big"
    assert s.preset == "big"            # the value changed; only the view failed
    off()
    rec = Recorder()
    s.subscribe(None, rec)
    s.preset = "nerfacto"
    assert rec.events == [Changed("preset", "big", "nerfacto")]


def test_assignment_from_another_thread_refused() -> None:
    s = EditorState()
    errors: list[BaseException] = []

    def worker() -> None:
        try:
            s.preset = "big"
        except RuntimeError as exc:
            errors.append(exc)

    t = threading.Thread(target=worker, name="rogue-worker")
    t.start()
    t.join()
    assert len(errors) == 1 and "'rogue-worker'" in str(errors[0])
    assert s.preset == "cpu-fast"


def test_job_events_fold_into_jobs_field() -> None:
    s = EditorState()
    rec = Recorder()
    s.subscribe("jobs", rec)
    s.apply_job_event(JobStarted(1, "Training"))
    s.apply_job_event(JobProgress(1, Progress(5, 10, "step 5", 2.0)))
    s.apply_job_event(JobProgress(1, Progress(5, 10, "step 5", 2.0)))   # same: no event
    s.apply_job_event(JobFinished(1, "ok"))
    assert len(rec.events) == 3
    st = s.job(1)
    assert st is not None and st.phase == "finished" and st.result == "ok"
    assert st.progress == Progress(5, 10, "step 5", 2.0) and st.progress.fraction == 0.5
    s.dismiss_job(1)
    assert s.jobs == () and len(rec.events) == 4


def test_camera_matrix_round_trip_and_fields_listed() -> None:
    m = [[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]]
    assert CameraView.from_matrix(m, 45.0).matrix() == m
    assert FIELDS == ("project", "jobs", "camera", "selection", "preset", "language", "edits")


def test_editor_core_imports_no_gui_and_nothing_heavy() -> None:
    # The core must load without Open3D (or torch): the GUI layer and the CLI sit on top of it.
    import subprocess
    import sys
    code = ("import sys\n"
            "import cloudstudio.editor.state, cloudstudio.editor.jobs, cloudstudio.editor.commands\n"
            "import cloudstudio.editor.render_loop, cloudstudio.editor.i18n\n"
            "print(','.join(m for m in ('open3d', 'torch', 'pycolmap', 'cv2', 'pyrender') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
