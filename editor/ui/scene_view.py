"""The 3D viewport: the proxy at display rate, the radiance field in place once the camera rests.

World = the capture frame (see view_camera). Layers of the Open3DScene, allocated once and
replaced only when their content changes: ``proxy`` (coloured point cloud: SfM points first, then
the cloud baked from training snapshots), ``cameras`` (capture frusta, a LineSet), ``labels``
(object colours, optional) and ``selection`` (the selected object's points).

Each tick (main thread, wall clock) compares Open3D's view matrix with the last one: a change is
a CameraMoved for the pure editor.render_loop machine, then a Tick. Its effects are carried out
here: RequestRender -> a task on the FieldWorker rendering the current TrainedModel snapshot at
that rung (nerf.render_api.render_view); ShowImage -> the image becomes the scene background and
the geometry is hidden; ShowProxy -> geometry back; CancelRender -> the worker's cancel tokens.
Timings of each rung (rest -> shown) are kept in ``timings`` for the benchmark.

Thread affinity: everything here runs on the GUI main thread except the task functions, which
run on the FieldWorker thread and touch no widget.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from cloudstudio.editor import render_loop as rl
from cloudstudio.editor.state import CameraView
from cloudstudio.editor.ui import view_camera as vc
from cloudstudio.editor.ui.field_worker import FieldWorker
from open3d.visualization import gui, rendering

BACKGROUND = [0.08, 0.08, 0.1, 1.0]
# Rays per render_view chunk for the viewport. The C++ hash grid holds the GIL for a whole call
# (nerf/csrc/hashgrid.cpp binds without gil_scoped_release), so the main loop stalls for as long
# as one chunk takes; 2048 rays keep that near a frame or two instead of the 32768-ray default's
# seconds (bench/editor.py measures the stalls).
VIEW_CHUNK_RAYS = 2048


@dataclass
class RungTiming:
    divisor: int
    size: tuple[int, int]
    seconds_from_move: float | None  # since the camera last moved (None: it never moved)
    seconds_from_request: float
    render_seconds: float


@dataclass
class ViewStats:
    rungs: list[RungTiming] = field(default_factory=list)
    shown_level: int | None = None   # ladder index of the field image showing, None: proxy
    frames_with_motion: int = 0


def _material(point_size: float = 3.0, line: bool = False) -> rendering.MaterialRecord:
    m = rendering.MaterialRecord()
    m.shader = "unlitLine" if line else "defaultUnlit"
    m.point_size = point_size
    if line:
        m.line_width = 1.5
    return m


# rungs this coarse (1/8, 1/4) render with nerf's "preview" sampling (fewer samples per ray): they
# are on screen for a fraction of a second before the next rung replaces them, and the first one
# is what the rest -> first image time (target 150 ms) waits for
PREVIEW_DIVISOR = 4


class SceneView:
    """The SceneWidget and its render loop (see module docstring)."""

    def __init__(self, window: gui.Window, worker: FieldWorker, state, on_error,
                 max_side: int = 320, rest_ms: int = rl.RenderLoopConfig.rest_ms) -> None:
        self.window, self.worker, self.state, self.on_error = window, worker, state, on_error
        self.widget = gui.SceneWidget()
        self.widget.scene = rendering.Open3DScene(window.renderer)
        self.widget.scene.set_background(BACKGROUND)
        self.widget.scene.show_axes(False)
        self.widget.set_on_mouse(self._on_mouse)
        self.max_side = max_side
        self.loop = rl.RenderLoop(rl.RenderLoopConfig(rest_ms=rest_ms))
        self.tm = None  # the TrainedModel snapshot the field renders come from
        self.stats = ViewStats()
        self.cameras: list = []  # [(Intrinsics, c2w)] of the capture
        self.up = np.array([0.0, 0.0, 1.0])
        self.center = np.zeros(3)
        self.on_click = None  # fn(u, v) for picks (pixel coordinates in the viewport)
        self._last_view: np.ndarray | None = None
        self._request_t: dict[tuple[int, int], float] = {}
        self.show_cameras = True

    # ---------------------------------------------------------------- layers
    def set_points(self, name: str, points: np.ndarray, colors: np.ndarray, size: float = 3.0) -> None:
        """Replace layer `name` with a coloured point cloud (colors (N,3) uint8)."""
        scene = self.widget.scene
        if scene.has_geometry(name):
            scene.remove_geometry(name)
        if points is None or len(points) == 0:
            return
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255.0)
        scene.add_geometry(name, pc, _material(size))
        scene.show_geometry(name, self.stats.shown_level is None)

    def set_cameras(self, cameras: list, up: np.ndarray) -> None:
        """Capture cameras [(Intrinsics, c2w)] as frusta sized to the scene."""
        self.cameras, self.up = cameras, np.asarray(up, np.float64)
        scene = self.widget.scene
        if scene.has_geometry("cameras"):
            scene.remove_geometry("cameras")
        if not cameras:
            return
        centres = np.array([c[:3, 3] for _, c in cameras])
        extent = float(np.linalg.norm(centres.max(0) - centres.min(0))) or 1.0
        lines = o3d.geometry.LineSet()
        for intr, c2w in cameras[:: max(1, len(cameras) // 60)]:
            lines += o3d.geometry.LineSet.create_camera_visualization(
                intr.width, intr.height, intr.K, np.linalg.inv(c2w), 0.03 * extent)
        lines.paint_uniform_color([1.0, 0.75, 0.1])
        scene.add_geometry("cameras", lines, _material(line=True))
        scene.show_geometry("cameras", self.show_cameras and self.stats.shown_level is None)

    def set_show_cameras(self, show: bool) -> None:
        self.show_cameras = show
        if self.widget.scene.has_geometry("cameras"):
            self.widget.scene.show_geometry("cameras", show and self.stats.shown_level is None)

    # ---------------------------------------------------------------- camera
    def viewport_intrinsics(self):
        f = self.widget.frame
        return vc.intrinsics_from_projection(self.widget.scene.camera.get_projection_matrix(),
                                             max(1, f.width), max(1, f.height))

    def current_c2w(self) -> np.ndarray:
        return vc.c2w_from_view_matrix(self.widget.scene.camera.get_view_matrix())

    def look_from(self, c2w: np.ndarray) -> None:
        center, eye, up = vc.look_at_from_c2w(c2w, float(np.linalg.norm(c2w[:3, 3] - self.center)) or 1.0)
        self.widget.look_at(center, eye, up)

    def reset_view(self) -> None:
        """Frame the scene and look from the first capture camera (where the field is best)."""
        bbox = self.widget.scene.bounding_box
        self.center = np.asarray(bbox.get_center()) if not bbox.is_empty() else np.zeros(3)
        fr = self.widget.frame
        self.widget.setup_camera(60.0, bbox, self.center)
        if self.cameras:
            self.look_from(self.cameras[0][1])
        if fr.width > 0:
            self.widget.scene.camera.set_projection(60.0, fr.width / fr.height, 0.01, 1000.0,
                                                    rendering.Camera.FovType.Vertical)

    def orbit(self, degrees: float) -> None:
        self.look_from(vc.orbit(self.current_c2w(), self.center, np.radians(degrees), self.up))

    # ---------------------------------------------------------------- field
    def set_field(self, tm) -> None:
        """A new TrainedModel snapshot (main thread)."""
        self.tm = tm
        self._apply(rl.FieldUpdated())

    def tick(self) -> None:
        """Once per main-loop iteration: detect camera motion, advance the render loop."""
        now = time.monotonic()
        view = np.asarray(self.widget.scene.camera.get_view_matrix(), np.float64)
        if self._last_view is None or not np.allclose(view, self._last_view, atol=1e-9):
            moved = self._last_view is not None
            self._last_view = view
            if moved:
                self.stats.frames_with_motion += 1
                self._apply(rl.CameraMoved(int(now * 1000)))
            self._publish_camera()
        self._apply(rl.Tick(int(now * 1000)))

    def _publish_camera(self) -> None:
        try:
            c2w = self.current_c2w()
            intr = self.viewport_intrinsics()
            self.state.camera = CameraView.from_matrix(c2w, vc.fov_y_deg(intr))
        except ValueError:
            pass  # a degenerate camera during setup; the next tick publishes a good one

    def _apply(self, event) -> None:
        self.loop, effects = rl.step(self.loop, event)
        for eff in effects:
            if isinstance(eff, rl.RequestRender):
                self._request(eff)
            elif isinstance(eff, rl.ShowImage):
                self._show_image(eff)
            elif isinstance(eff, rl.ShowProxy):
                self._show_geometry(True)
            elif isinstance(eff, rl.CancelRender):
                self.worker.cancel_all()
            elif isinstance(eff, rl.ReportRenderError):
                self.on_error(eff.message)

    def _request(self, req: rl.RequestRender) -> None:
        tm, c2w = self.tm, self.current_c2w()
        intr = vc.scaled_for_divisor(self.viewport_intrinsics(), req.divisor, self.max_side)
        key = (req.generation, req.level)
        self._request_t[key] = time.monotonic()

        def render(cancel):
            from cloudstudio.nerf.render_api import render_view
            t0 = time.perf_counter()
            view = render_view(tm, intr, c2w, chunk=VIEW_CHUNK_RAYS, cancel=cancel,
                               quality="preview" if req.divisor >= PREVIEW_DIVISOR else "full")
            return None if view is None else (view, intr, time.perf_counter() - t0)

        self.worker.submit(render, lambda r: self._apply(rl.RenderDone(req.generation, req.level, r)),
                           lambda exc: self._apply(rl.RenderFailed(req.generation, req.level, str(exc))))

    def _show_image(self, eff: rl.ShowImage) -> None:
        view, intr, seconds = eff.image
        rgb = np.ascontiguousarray(np.round(np.clip(view.rgb, 0, 1) * 255).astype(np.uint8))
        self.widget.scene.set_background(BACKGROUND, o3d.geometry.Image(rgb))
        first = self.stats.shown_level is None
        self.stats.shown_level = eff.level
        if first:
            self._show_geometry(False)
        self.last_field = (view, intr, self.current_c2w())
        now = time.monotonic()
        t_req = self._request_t.pop((eff.generation, eff.level), now)
        moved = self.loop.last_move_ms
        self.stats.rungs.append(RungTiming(eff.divisor, (intr.width, intr.height),
                                           None if moved is None else now - moved / 1000.0,
                                           now - t_req, seconds))
        self.widget.force_redraw()

    def _show_geometry(self, show: bool) -> None:
        scene = self.widget.scene
        if show:
            self.stats.shown_level = None
            scene.set_background(BACKGROUND, None)
        for name in ("proxy", "labels", "selection"):
            if scene.has_geometry(name):
                scene.show_geometry(name, show)
        if scene.has_geometry("cameras"):
            scene.show_geometry("cameras", show and self.show_cameras)

    @property
    def field_showing(self) -> bool:
        return self.stats.shown_level is not None

    @property
    def full_showing(self) -> bool:
        return self.stats.shown_level == len(self.loop.config.ladder) - 1

    # ---------------------------------------------------------------- input
    def _on_mouse(self, event) -> int:
        """Ctrl+click picks an object; everything else goes to Open3D's camera controls."""
        if event.type == gui.MouseEvent.Type.BUTTON_DOWN and event.is_modifier_down(gui.KeyModifier.CTRL) \
                and self.on_click is not None:
            f = self.widget.frame
            self.on_click(event.x - f.x, event.y - f.y)
            return gui.Widget.EventCallbackResult.CONSUMED
        return gui.Widget.EventCallbackResult.IGNORED
