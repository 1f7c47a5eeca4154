"""Real room-scale captures for `cloudstudio bench nerf --scene NAME` (issue 24).

The registry ``ROOMS``: for each room, where it comes from (public repository, commit, folder,
licence), how it is laid out once staged (``format``: colmap / llff / transforms / video) and
how it is split: every 8th image by sorted name held out (indices 0, 8, 16, ...; the rule cup
uses, ``SceneData.split(8)``). No data is kept in this repository; the bench JSON carries the
room's ``source_record`` (repository + commit) so a result names the data it was measured on.

Where the rooms are (``room_folder``): ``--data DIR`` (DIR/<name>, or DIR itself when it is
the room's folder), else ``$CLOUDSTUDIO_REAL_ROOMS``/<name>, else ``realrooms/<name>`` beside the
shared data folder (``bench.data.data_dir().parent / "realrooms"``). A missing room is an
InputError that says which repository and commit to fetch and how to stage it
(images at about 960 px wide, the intrinsics scaled with them; a PROVENANCE.json beside them).

``room_video`` is the shared data's bedroom video (``data_dir()/room_video/room.mp4``; ``--data``
is then the shared data folder): it has no cameras, so ``load_room`` ingests it into
``WORK/room_video`` (``cloudstudio.io.ingest.ingest``, minutes) and reuses that project when
WORK already holds one, then loads it with ``io.scenefile.load_scene``.

Import-light: only the standard library at module level (the CLI imports bench/nerf.py's parser).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

ROOMS_ENV = "CLOUDSTUDIO_REAL_ROOMS"
FORMATS = ("colmap", "llff", "transforms", "video")
HOLDOUT_EVERY = 8
SPLIT = "every 8th image by sorted name held out"


@dataclass(frozen=True)
class RealRoom:
    """One real room capture. ``path``: the folder (or file) in ``repository`` at ``commit``;
    ``image_scale``: the bench's default ``--image-scale`` on the staged images."""

    name: str
    repository: str
    commit: str
    path: str
    format: str
    licence: str
    what: str
    staged: str
    image_scale: float = 0.5

    def source_record(self) -> dict:
        """The bench JSON's "source": where the data came from, as the registry records it."""
        return {"repository": self.repository, "commit": self.commit, "path": self.path,
                "format": self.format, "licence": self.licence, "split": SPLIT}


ROOMS: dict[str, RealRoom] = {room.name: room for room in (
    RealRoom(
        name="room_video",
        repository="Rheacoutinho/humanoid-perception-3d-reconstruction",
        commit="4d65b919a64d7ecd657608de67b1425d74872fd4",  # the shared data README's 4d65b91
        path="room.mp4",
        format="video",
        licence="none stated: test material only",
        what="a real bedroom walkthrough, phone video 848x364, 18.7 s (little parallax)",
        staged="the shared data folder's room_video/room.mp4 (bench.data.data_dir()); ingested into WORK",
        image_scale=1.0),
    RealRoom(
        name="real_estate_room",
        repository="sabinleee/REAL",
        commit="c889c437571acef58a5348f13176746fc369bffb",
        path="data/room",
        format="colmap",
        licence="MIT (the repository's LICENSE)",
        what="a real studio room (kitchenette, desk, guitar, bed, windows): 35 phone frames 1920x1080, "
             "COLMAP sparse/0 (one OPENCV camera, 5740 points)",
        staged="images/ resized to 960x540 and sparse/0 with the camera rescaled to match"),
    RealRoom(
        name="llff_room",
        repository="Javlon3002/For_NeX",
        commit="520b810b81f815a6781d957d004ff4c0011e4f30",
        path="dataset/room",
        format="colmap",
        licence="none stated for the data (the LLFF scenes are the NeRF/LLFF authors'): test material only",
        what="the LLFF 'room' scene (a real conference room, forward-facing): 41 photos 996x746 "
             "(img001..img041) with the repository's COLMAP sparse/0 (one PINHOLE camera, 6111 points)",
        staged="images/ and sparse/0 copied as the repository holds them (its 14-column poses_bounds.npy "
               "is not LLFF's and is not used)"),
    RealRoom(
        name="indoor_hall",
        repository="krisa89/localrf",
        commit="314305153a58d9ca12bfc3f445ec3848a87c6097",
        path="data/indoor",
        format="transforms",
        licence="none stated for the data: test material only",
        what="a real phone walkthrough of a building's open lounge and corridor: 1030 frames 1920x1080 "
             "with a COLMAP-made transforms.json (OpenCV distortion), no sparse points",
        staged="frames 000480..000717, every 3rd (80), resized to 960x540; transforms.json with the "
               "intrinsics scaled to match and ply_file_path points3D.ply: sparse points triangulated from "
               "its fixed cameras with cloudstudio.io.triangulate"),
)}


def room_names() -> tuple[str, ...]:
    return tuple(ROOMS)


def is_real_room(name: str) -> bool:
    return name in ROOMS


def rooms_dir() -> Path:
    """``$CLOUDSTUDIO_REAL_ROOMS``, else ``realrooms`` beside the shared data folder."""
    explicit = os.environ.get(ROOMS_ENV)
    if explicit:
        return Path(explicit).expanduser()
    from cloudstudio.bench.data import data_dir
    return data_dir().parent / "realrooms"


def _how_to_get(room: RealRoom) -> str:
    if room.format == "video":
        return (f"Pass --data with the shared data folder that holds room_video/room.mp4 (from "
                f"{room.repository} @ {room.commit[:7]}), or set $CLOUDSTUDIO_DATA.")
    layout = {"colmap": "images/ + sparse/0", "llff": "images/ + poses_bounds.npy",
              "transforms": "images/ + transforms.json"}[room.format]
    return (f"Fetch {room.repository} @ {room.commit} and stage its {room.path} as <rooms>/{room.name}/ "
            f"({layout}; {room.staged}); then pass --data <rooms> or set ${ROOMS_ENV}.")


def _has_layout(folder: Path, fmt: str) -> bool:
    if fmt == "colmap":
        return (folder / "sparse" / "0").is_dir() and (folder / "images").is_dir()
    if fmt == "llff":
        return (folder / "poses_bounds.npy").is_file() and (folder / "images").is_dir()
    if fmt == "transforms":
        return (folder / "transforms.json").is_file()
    return (folder / "room_video" / "room.mp4").is_file()


def room_folder(name: str, data: Path | None = None) -> Path:
    """The staged folder of room `name` (for room_video: the shared data folder); InputError
    saying where to get it when it is missing."""
    from cloudstudio.io.errors import InputError

    room = ROOMS.get(name)
    if room is None:
        raise InputError(f"'{name}' is not a registered real room.", f"Choose one of {', '.join(ROOMS)}.")
    if room.format == "video":
        from cloudstudio.bench.data import data_dir
        candidates = [Path(data)] if data is not None else [data_dir()]
    else:
        candidates = [Path(data) / name, Path(data)] if data is not None else [rooms_dir() / name]
    for folder in candidates:
        if _has_layout(folder, room.format):
            return folder
    raise InputError(f"The real room '{name}' is missing (looked in {', '.join(str(c) for c in candidates)}).",
                     _how_to_get(room))


def ingest_room_video(video: Path, work: Path) -> Path:
    """WORK/room_video: the ingested project of `video`, reused when WORK already holds one."""
    project = work / "room_video"
    if (project / "sfm" / "scene.json").is_file():
        print(f"Reusing the ingested room_video project in {project}", file=sys.stderr)
        return project
    from cloudstudio.io.ingest import ingest
    print(f"Ingesting {video} into {project} (minutes) ...", file=sys.stderr)
    summary = ingest(video, project, overwrite=project.exists())
    print("\n".join(summary.lines()), file=sys.stderr)
    return project


def load_room(name: str, data: Path | None, work: Path):
    """-> (SceneData, train indices, test indices, split description) of real room `name`."""
    from cloudstudio.io.errors import InputError

    room = ROOMS[name]
    folder = room_folder(name, data)
    if room.format == "video":
        from cloudstudio.io.scenefile import load_scene as load_project_scene
        project = ingest_room_video(folder / "room_video" / "room.mp4", Path(work))
        scene = load_project_scene(project, holdout_every=HOLDOUT_EVERY)
    elif room.format == "colmap":
        from cloudstudio.io.dataset import load_colmap_model
        scene = load_colmap_model(folder / "sparse" / "0", folder / "images")
    elif room.format == "llff":
        from cloudstudio.io.dataset import load_llff
        scene = load_llff(folder / "poses_bounds.npy", folder / "images")
    else:
        from cloudstudio.io.dataset import load_transforms_json
        scene = load_transforms_json(folder / "transforms.json")
    _split_by_name(scene)
    if not scene.test_indices or not scene.train_indices:
        raise InputError(f"The real room '{name}' in {folder} has {len(scene)} images: too few to hold out "
                         f"every {HOLDOUT_EVERY}th.", _how_to_get(room))
    return scene, scene.train_indices, scene.test_indices, SPLIT


def _split_by_name(scene) -> None:
    """Hold out every 8th image by sorted file name (the index order of cup's COLMAP loader)."""
    order = sorted(range(len(scene)), key=lambda i: scene.image_paths[i].name)
    test = sorted(order[::HOLDOUT_EVERY])
    held = set(test)
    scene.test_indices = test
    scene.train_indices = [i for i in range(len(scene)) if i not in held]
