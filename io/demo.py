"""`cloudstudio demo`: the built-in demo room, generated and ingested with no input.

The room comes from io.synthetic (named scene "demo": a furnished living room filmed along a
hand-held walk, 640x480). Re-running reuses an already rendered room and rebuilds the demo project;
the earlier demo project is replaced only once the new one is complete (it holds nothing the user
made: it is regenerated from the seed).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable

from cloudstudio.io.errors import ProjectError


def demo_capture_config():
    """Keyframe settings for the demo video.

    The demo room is rendered at 10 fps with every frame already about as far from the last as a
    keyframe (1-2.5 % of the image diagonal), so the default min_motion (tuned for 30 fps phone
    video) would drop a third of it; 1 % keeps nearly all 90 frames.
    """
    from cloudstudio.io.capture import CaptureConfig
    return CaptureConfig(min_motion=0.01)


def demo_room(out: Path, progress: Callable[[str, int, int], None] | None = None) -> Path:
    """Render the demo room into out/demo-room unless a complete copy is already there."""
    from cloudstudio.io.atomic import atomic_dir
    from cloudstudio.io.synthetic import named_scene, write_scene
    room = out / "demo-room"
    if (room / "gt.json").is_file() and (room / "video.mp4").is_file():
        return room
    if room.exists():
        raise ProjectError(f"'{room}' exists but is not a complete demo room.",
                           "Delete that folder or choose another --out folder.")
    out.mkdir(parents=True, exist_ok=True)
    with atomic_dir(room) as tmp:
        write_scene(tmp, named_scene("demo"),
                    progress=(lambda d, t, *_: progress("render", d, t)) if progress else None)
    return room


def run_demo(out: Path, progress: Callable[[str, int, int], None] | None = None):
    """Generate (or reuse) the demo room and ingest its video into out/demo-project."""
    from cloudstudio.io.ingest import ingest
    out = Path(out).expanduser()
    room = demo_room(out, progress)
    project = out / "demo-project"
    if (project / "project.json").is_file():
        print(f"Rebuilding the demo project in {project}", file=sys.stderr)
    elif project.exists() and any(project.iterdir()):
        raise ProjectError(f"'{project}' exists and is not a cloudstudio demo project; it was left untouched.",
                           "Choose another --out folder.")
    return ingest(room / "video.mp4", project, overwrite=project.exists(),
                  capture_config=demo_capture_config(), progress=progress)
