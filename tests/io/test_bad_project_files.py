"""Bad-input corpus for the project's own files (issue 21): project.json, sfm/scene.json +
points.ply, labels/segments.json + field.npz, model/checkpoint.pt (its metadata and its tensors), model/config.json and
model/checkpoint.json, generated in tmp_path from one tiny trained project.

Every case breaks one file and asserts that its loader raises the project's UserError
(ProjectError / InputError) naming that file, never another exception; a few go through the CLI
(exit 2, no traceback). Checkpoints are only ever read with weights_only=True: a pickle that
would run code is refused without running it. Property tests (Hypothesis) mutate each file and
assert it either loads or raises a UserError.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import shutil
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloudstudio.io.errors import UserError
from cloudstudio.io.project import Project
from cloudstudio.nerf import checkpoint as ckpt
from cloudstudio.nerf.render_api import TrainedModel
from cloudstudio.nerf.training import saved_config
from cloudstudio.segmentation.label_field import LabelField
from cloudstudio.segmentation.scene import PanopticScene, Segment

PWNED = Path("/tmp/cloudstudio-test-pwned")


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """A project with a 2-step model and labels of three segments."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.cli import main
    from cloudstudio.io.synthetic import write_scene
    root = tmp_path_factory.mktemp("badproj")
    ds = write_scene(root / "room", "bench-room", n_views=6, width=48, height=36).transforms.parent
    proj = root / "project"
    assert main(["import", str(ds), "-o", str(proj), "-q", "--no-triangulate"]) == 0
    assert main(["train", str(proj), "-q", "--max-steps", "2", "--no-early-stop"]) == 0
    pts = np.random.default_rng(0).random((60, 3))
    field = LabelField(pts, np.repeat(np.arange(1, 4), 20), 0.05)
    PanopticScene(field, [Segment(1, 1, "floor", (200, 200, 200)), Segment(2, 9, "object_1", (255, 0, 0)),
                          Segment(3, 4, "table", (0, 255, 0), visible=False)]).save(proj)
    return proj


@pytest.fixture
def project(good: Path, tmp_path: Path) -> Path:
    dest = tmp_path / "p"
    shutil.copytree(good, dest)
    return dest


def state_of(project: Path) -> dict:
    return torch.load(project / "model" / ckpt.CHECKPOINT_NAME, weights_only=True)


def save_state(project: Path, state: Any) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    (project / "model" / ckpt.CHECKPOINT_NAME).write_bytes(buf.getvalue())


def assert_refused(load: Callable[[], Any], names: str) -> None:
    with pytest.raises(UserError) as info:
        load()
    assert names in str(info.value), str(info.value)


# ---------------------------------------------------------------------------- project.json
def _doc(mutate: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(project: Path) -> None:
        path = project / "project.json"
        doc = json.loads(path.read_text())
        mutate(doc)
        path.write_text(json.dumps(doc, allow_nan=True))
    return apply


def _set(key, value):
    return _doc(lambda d: d.__setitem__(key, value))


def _drop(key):
    return _doc(lambda d: d.pop(key))


def _raw(rel: str, data: bytes) -> Callable[[Path], None]:
    return lambda project: (project / rel).write_bytes(data)


PROJECT_CASES = {
    "empty": _raw("project.json", b""),
    "truncated": _raw("project.json", b'{"schema_version": 1, "app'),
    "not-utf8": _raw("project.json", b"\xff\xfe{}"),
    "a-list": _raw("project.json", b"[1, 2]"),
    "a-string": _raw("project.json", b'"project"'),
    "null": _raw("project.json", b"null"),
    "deep-nesting": _raw("project.json", b"[" * 100_000),
    "nan-literal": _set("schema_version", float("nan")),
    "schema-string": _set("schema_version", "1"),
    "schema-bool": _set("schema_version", True),
    "schema-zero": _set("schema_version", 0),
    "schema-float": _set("schema_version", 1.0),
    "schema-newer": _set("schema_version", 99),
    "no-schema": _drop("schema_version"),
    "no-stages": _drop("stages"),
    "no-edits": _drop("edits"),
    "no-created": _drop("created"),
    "stages-a-list": _set("stages", []),
    "stage-a-string": _set("stages", {"train": "done"}),
    "edits-a-dict": _set("edits", {}),
    "settings-null": _set("settings", None),
    "source-a-list": _set("source", ["video.mp4"]),
    "app-version-number": _set("app_version", 1.2),
    "created-number": _set("created", 20261218),
    "modified-list": _set("modified", []),
    "a-directory": lambda p: ((p / "project.json").unlink(), (p / "project.json").mkdir()),
}


@pytest.mark.parametrize("name", sorted(PROJECT_CASES))
def test_damaged_project_json_is_refused(project: Path, name: str) -> None:
    PROJECT_CASES[name](project)
    assert_refused(lambda: Project.open(project), "project.json")


# ---------------------------------------------------------------------------- sfm/
def _scene(mutate: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(project: Path) -> None:
        path = project / "sfm" / "scene.json"
        doc = json.loads(path.read_text())
        mutate(doc)
        path.write_text(json.dumps(doc, allow_nan=True))
    return apply


SCENE_CASES = {
    "scene-garbage": (_raw("sfm/scene.json", b"{\x00"), "scene.json"),
    "scene-deep": (_raw("sfm/scene.json", b"[" * 100_000), "scene.json"),
    "scene-a-list": (_raw("sfm/scene.json", b"[]"), "scene.json"),
    "scene-newer": (_scene(lambda d: d.__setitem__("schema", 9)), "scene.json"),
    "scene-schema-string": (_scene(lambda d: d.__setitem__("schema", "1")), "scene.json"),
    "scene-no-c2w": (_scene(lambda d: d.pop("c2w")), "scene.json"),
    "scene-c2w-nan": (_scene(lambda d: d["c2w"][0][0].__setitem__(0, float("nan"))), "scene.json"),
    "scene-c2w-3x4": (_scene(lambda d: d["c2w"][0].pop()), "scene.json"),
    "scene-c2w-string": (_scene(lambda d: d.__setitem__("c2w", "identity")), "scene.json"),
    "scene-one-c2w-short": (_scene(lambda d: d["c2w"].pop()), "scene.json"),
    "scene-frames-number": (_scene(lambda d: d.__setitem__("frames", 5)), "scene.json"),
    "scene-frames-empty": (_scene(lambda d: d.update(frames=[], intrinsics=[], c2w=[])), "scene.json"),
    "scene-intrinsics-string": (_scene(lambda d: d["intrinsics"].__setitem__(0, "x")), "scene.json"),
    "scene-intrinsics-no-fx": (_scene(lambda d: d["intrinsics"][0].pop("fx")), "scene.json"),
    "scene-intrinsics-negative": (_scene(lambda d: d["intrinsics"][0].__setitem__("width", -5)),
                                  "scene.json"),
    "scene-up-zero": (_scene(lambda d: d.__setitem__("up", [0, 0, 0])), "scene.json"),
    "scene-normalization-2x2": (_scene(lambda d: d.__setitem__("normalization", [[1, 0], [0, 1]])),
                                "scene.json"),
    "points-missing": (lambda p: (p / "sfm" / "points.ply").unlink(), "points.ply"),
    "points-garbage": (_raw("sfm/points.ply", b"ply\nformat garbage\n"), "points.ply"),
    "points-empty": (_raw("sfm/points.ply", b""), "points.ply"),
    "points-claims-a-billion": (_raw("sfm/points.ply", b"ply\nformat binary_little_endian 1.0\n"
                                     b"element vertex 1000000000\nproperty float x\n"
                                     b"property float y\nproperty float z\nend_header\n"),
                                "points.ply"),
}


@pytest.mark.parametrize("name", sorted(SCENE_CASES))
def test_damaged_cameras_are_refused(project: Path, name: str) -> None:
    from cloudstudio.nerf.data import load_project_scene
    breaks, names = SCENE_CASES[name]
    breaks(project)
    assert_refused(lambda: load_project_scene(project), names)


# ---------------------------------------------------------------------------- labels
def _labels(mutate: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(project: Path) -> None:
        path = project / "labels" / "segments.json"
        doc = json.loads(path.read_text())
        mutate(doc)
        path.write_text(json.dumps(doc, allow_nan=True))
    return apply


def _seg(key, value, k: int = 0):
    return _labels(lambda d: d["segments"][k].__setitem__(key, value))


def _npz(**arrays) -> Callable[[Path], None]:
    def apply(project: Path) -> None:
        path = project / "labels" / "field.npz"
        with np.load(path) as z:
            have = {k: z[k] for k in z.files}
        have.update(arrays)
        buf = io.BytesIO()
        np.savez(buf, **{k: v for k, v in have.items() if v is not None})
        path.write_bytes(buf.getvalue())
    return apply


def _object_npz(project: Path) -> None:
    buf = io.BytesIO()
    np.savez(buf, points=np.array([{"a": 1}], dtype=object), segment=np.zeros(1, np.int32))
    (project / "labels" / "field.npz").write_bytes(buf.getvalue())


LABEL_CASES = {
    "segments-garbage": (_raw("labels/segments.json", b"{\x00\x01"), "segments.json"),
    "segments-a-list": (_raw("labels/segments.json", b"[]"), "segments.json"),
    "segments-missing": (lambda p: (p / "labels" / "segments.json").unlink(), "segments.json"),
    "wrong-format": (_labels(lambda d: d.__setitem__("format", "other")), "segments.json"),
    "newer-version": (_labels(lambda d: d.__setitem__("version", 7)), "segments.json"),
    "voxel-negative": (_labels(lambda d: d.__setitem__("voxel", -1)), "segments.json"),
    "voxel-nan": (_labels(lambda d: d.__setitem__("voxel", float("nan"))), "segments.json"),
    "voxel-string": (_labels(lambda d: d.__setitem__("voxel", "0.05")), "segments.json"),
    "up-zero": (_labels(lambda d: d.__setitem__("up", [0, 0, 0])), "segments.json"),
    "up-two": (_labels(lambda d: d.__setitem__("up", [0, 1])), "segments.json"),
    "no-segments": (_labels(lambda d: d.pop("segments")), "segments.json"),
    "segments-a-dict": (_labels(lambda d: d.__setitem__("segments", {"1": {}})), "segments.json"),
    "id-string": (_seg("id", "1"), "segments.json"),
    "id-zero": (_seg("id", 0), "segments.json"),
    "id-huge": (_seg("id", 10**12), "segments.json"),  # would size a per-id table
    "id-duplicate": (_seg("id", 2), "segments.json"),
    "class-300": (_seg("class", 300), "segments.json"),
    "colour-two": (_seg("colour", [1, 2]), "segments.json"),
    "colour-negative": (_seg("colour", [1, 2, -3]), "segments.json"),
    "name-number": (_seg("name", 5), "segments.json"),
    "visible-string": (_seg("visible", "yes"), "segments.json"),
    "segment-a-list": (_labels(lambda d: d["segments"].__setitem__(0, [1, 2])), "segments.json"),
    "npz-garbage": (_raw("labels/field.npz", b"PK\x03\x04garbage"), "field.npz"),
    "npz-empty": (_raw("labels/field.npz", b""), "field.npz"),
    "npz-missing": (lambda p: (p / "labels" / "field.npz").unlink(), "field.npz"),
    "npz-object-array": (_object_npz, "field.npz"),
    "npz-is-npy": (lambda p: np.save(p / "labels" / "field.npz.npy", np.zeros(3)) or
                   os.replace(p / "labels" / "field.npz.npy", p / "labels" / "field.npz"), "field.npz"),
    "npz-no-segment": (_npz(segment=None), "field.npz"),
    "points-2d": (_npz(points=np.zeros((60, 2), np.float32)), "field.npz"),
    "points-nan": (_npz(points=np.full((60, 3), np.nan, np.float32)), "field.npz"),
    "points-strings": (_npz(points=np.array([["a", "b", "c"]] * 60)), "field.npz"),
    "segment-short": (_npz(segment=np.ones(5, np.int32)), "field.npz"),
    "segment-float": (_npz(segment=np.ones(60, np.float32)), "field.npz"),
    "segment-negative": (_npz(segment=-np.ones(60, np.int32)), "field.npz"),
}


@pytest.mark.parametrize("name", sorted(LABEL_CASES))
def test_damaged_labels_are_refused(project: Path, name: str) -> None:
    breaks, names = LABEL_CASES[name]
    breaks(project)
    assert_refused(lambda: PanopticScene.load(project), names)


def test_good_labels_load(project: Path) -> None:
    scene = PanopticScene.load(project)
    assert sorted(scene.segments) == [1, 2, 3] and not scene.segments[3].visible


# ---------------------------------------------------------------------------- checkpoint.pt
class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {PWNED}",))


def _ckpt(mutate: Callable[[dict], Any]) -> Callable[[Path], None]:
    def apply(project: Path) -> None:
        state = state_of(project)
        out = mutate(state)
        save_state(project, state if out is None else out)
    return apply


def _first_tensor(state: dict) -> str:
    return next(k for k, v in state["model"].items() if isinstance(v, torch.Tensor) and v.numel() > 1)


def _evil(project: Path) -> None:
    (project / "model" / ckpt.CHECKPOINT_NAME).write_bytes(pickle.dumps({"model": _Evil()}))


CHECKPOINT_CASES = {
    "garbage": _raw("model/checkpoint.pt", os.urandom(3000)),
    "empty": _raw("model/checkpoint.pt", b""),
    "truncated": lambda p: (p / "model" / ckpt.CHECKPOINT_NAME).write_bytes(
        (p / "model" / ckpt.CHECKPOINT_NAME).read_bytes()[:5000]),
    "code-in-pickle": _evil,
    "a-class-instance": lambda p: save_state(p, {"model": __import__("argparse").Namespace(a=1)}),
    "a-list": lambda p: save_state(p, [1, 2, 3]),
    "a-tensor": lambda p: save_state(p, torch.zeros(3)),
    "newer-format": _ckpt(lambda s: s.__setitem__("format", 99)),
    **{f"no-{k}": _ckpt(lambda s, k=k: s.pop(k)) for k in
       ("model", "config_json", "num_images", "to_model", "step")},
    "step-string": _ckpt(lambda s: s.__setitem__("step", "2")),
    "step-negative": _ckpt(lambda s: s.__setitem__("step", -1)),
    "num-images-zero": _ckpt(lambda s: s.__setitem__("num_images", 0)),
    "num-images-other": _ckpt(lambda s: s.__setitem__("num_images", 400)),  # embedding shape
    "to-model-3x3": _ckpt(lambda s: s.__setitem__("to_model", np.eye(3).tolist())),
    "to-model-nan": _ckpt(lambda s: s.__setitem__("to_model", np.full((4, 4), np.nan).tolist())),
    "to-model-zero": _ckpt(lambda s: s.__setitem__("to_model", np.zeros((4, 4)).tolist())),
    "config-garbage": _ckpt(lambda s: s.__setitem__("config_json", "{not json")),
    "config-a-list": _ckpt(lambda s: s.__setitem__("config_json", "[1]")),
    "config-unknown-key": _ckpt(lambda s: s.__setitem__(
        "config_json", json.dumps({**json.loads(s["config_json"]), "bogus": 1}))),
    "config-bad-preset": _ckpt(lambda s: s.__setitem__(
        "config_json", json.dumps({**json.loads(s["config_json"]), "model": 5}))),
    "model-not-a-dict": _ckpt(lambda s: s.__setitem__("model", [1, 2])),
    "model-string-value": _ckpt(lambda s: s["model"].__setitem__(_first_tensor(s), "weights")),
    "model-wrong-shape": _ckpt(lambda s: s["model"].__setitem__(_first_tensor(s), torch.zeros(1))),
    "model-missing-key": _ckpt(lambda s: s["model"].pop(_first_tensor(s))),
    "model-extra-key": _ckpt(lambda s: s["model"].__setitem__("extra.weight", torch.zeros(2))),
    "scene-fit-garbage": _ckpt(lambda s: s.__setitem__("scene_fit", {"aabb": "everywhere"})),
}


@pytest.mark.parametrize("name", sorted(CHECKPOINT_CASES))
def test_damaged_checkpoint_is_refused(project: Path, name: str) -> None:
    PWNED.unlink(missing_ok=True)
    CHECKPOINT_CASES[name](project)
    assert_refused(lambda: TrainedModel.load(project / "model", "cpu"), "checkpoint.pt")
    assert not PWNED.exists()  # weights_only: the pickled call never ran


CONFIG_CASES = {
    "garbage": b"{\x00",
    "not-utf8": b"\xff\xfe",
    "a-list": b"[]",
    "unknown-key": b'{"bogus": 1}',
    "nan": b'{"seed": NaN}',
}


@pytest.mark.parametrize("name", sorted(CONFIG_CASES))
def test_damaged_config_json_is_refused(project: Path, name: str) -> None:
    (project / "model" / ckpt.CONFIG_NAME).write_bytes(CONFIG_CASES[name])
    assert_refused(lambda: saved_config(project / "model"), "config.json")


@pytest.mark.parametrize("data", [b"{", b"[]", b'{"step": -1}', b'{"step": "2"}', b'{"train_seconds": 1}'])
def test_damaged_checkpoint_summary_is_refused(project: Path, data: bytes) -> None:
    (project / "model" / ckpt.SUMMARY_NAME).write_bytes(data)
    assert_refused(lambda: ckpt.read_summary(project / "model"), "checkpoint.json")


@pytest.mark.parametrize("name,argv", [
    ("project-garbage", ["train", "{p}", "-q", "--max-steps", "3"]),
    ("ckpt-wrong-shape", ["train", "{p}", "-q", "--max-steps", "3"]),
    ("ckpt-no-optimizers", ["train", "{p}", "-q", "--max-steps", "3"]),
    ("ckpt-garbage", ["export", "{p}", "-q", "--views", "2", "--what", "pointcloud"]),
    ("labels-garbage", ["export", "{p}", "-q", "--object", "2"]),
])
def test_the_cli_says_what_is_damaged(project: Path, name: str, argv: list[str], capsys) -> None:
    from cloudstudio.cli import main
    {"project-garbage": _raw("project.json", b"{"),
     "ckpt-wrong-shape": CHECKPOINT_CASES["model-wrong-shape"],
     "ckpt-no-optimizers": _ckpt(lambda s: s.pop("optimizers")),
     "ckpt-garbage": CHECKPOINT_CASES["garbage"],
     "labels-garbage": LABEL_CASES["segments-garbage"][0]}[name](project)
    assert main([a.replace("{p}", str(project)) for a in argv]) == 2
    err = capsys.readouterr().err
    assert "Error:" in err and "What to do:" in err and "Traceback" not in err


def test_corpus_size() -> None:
    n = (len(PROJECT_CASES) + len(SCENE_CASES) + len(LABEL_CASES) + len(CHECKPOINT_CASES)
         + len(CONFIG_CASES) + 5 + 5)
    assert n >= 100, n


# ---------------------------------------------------------------------------- properties
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**15, 10**15) | st.floats(allow_nan=True)
    | st.text(max_size=12),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=12)
SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _loads_or_user_error(load: Callable[[], Any]) -> None:
    try:
        load()
    except UserError:
        pass


@SETTINGS
@given(key=st.sampled_from(["schema_version", "app_version", "created", "modified", "source",
                            "settings", "stages", "edits", "other"]), value=JSON_VALUES)
def test_property_project_json(good, tmp_path_factory, key, value):
    folder = tmp_path_factory.mktemp("pj")
    doc = json.loads((good / "project.json").read_text())
    doc[key] = value
    (folder / "project.json").write_text(json.dumps(doc, allow_nan=True))
    _loads_or_user_error(lambda: Project.open(folder))


@SETTINGS
@given(data=st.data())
def test_property_project_json_bytes(good, tmp_path_factory, data):
    raw = bytearray((good / "project.json").read_bytes())
    for _ in range(data.draw(st.integers(1, 6))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    folder = tmp_path_factory.mktemp("pjb")
    (folder / "project.json").write_bytes(bytes(raw))
    _loads_or_user_error(lambda: Project.open(folder))


@SETTINGS
@given(key=st.sampled_from(["format", "version", "voxel", "up", "segments", "id", "class", "name",
                            "colour", "visible"]), value=JSON_VALUES)
def test_property_labels(good, tmp_path_factory, key, value):
    folder = tmp_path_factory.mktemp("lb")
    shutil.copytree(good / "labels", folder / "labels")
    path = folder / "labels" / "segments.json"
    doc = json.loads(path.read_text())
    (doc if key in ("format", "version", "voxel", "up", "segments") else doc["segments"][1])[key] = value
    path.write_text(json.dumps(doc, allow_nan=True))
    _loads_or_user_error(lambda: PanopticScene.load(folder))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(["format", "config_json", "step", "num_images", "to_model", "scene_fit",
                            "train_seconds"]), value=JSON_VALUES)
def test_property_checkpoint_metadata(good, key, value):
    state = torch.load(good / "model" / ckpt.CHECKPOINT_NAME, weights_only=True)
    state[key] = value
    _loads_or_user_error(lambda: TrainedModel.from_state(state, torch.device("cpu"), "checkpoint.pt"))
