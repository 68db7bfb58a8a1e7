"""The viser server: the scene's layers, the panel's toggles and the rasterizer panel.

:class:`ViewerServer` owns one ``viser.ViserServer`` on ``host:port``. The toggles write a new
:class:`~focusgs_warp.viewer.scene.ViewState`; :meth:`ViewerServer.set_state` (also the test's handle)
turns it into layers with :func:`~focusgs_warp.viewer.scene.scene_layers`, re-sending only nodes whose
name or variant changed and hiding the rest. Each browser camera move queues one render through
``focusgs_warp.ops.rasterize`` on a worker thread (the latest camera wins), shown in the panel with
its frame time (one panel image for all connected browsers: the view of the camera that moved last).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import socket
import threading

import numpy as np
import torch

from focusgs_warp.viewer.render import RenderMode, panel_size, render_frame, viewer_camera
from focusgs_warp.viewer.scene import (PART_LABELS, ColorBy, Layer, ViewerScene, ViewState, initial_view,
                                       scene_layers, visible_gaussians)


class PortInUseError(OSError):
    """The requested port is taken (viser itself would silently move to the next one)."""


class ViewerServer:
    """Serve one ViewerScene on ``http://host:port`` (port 0: any free port).

    Args:
        scene: what to show.
        host: interface to listen on (127.0.0.1: this machine only).
        port: TCP port; a taken port raises PortInUseError.
        device: where the rasterizer panel renders (cpu or cuda).
        render_size: long side of the panel render [px].
    """

    def __init__(self, scene: ViewerScene, *, host: str = "127.0.0.1", port: int = 8080,
                 device: torch.device | str = "cpu", render_size: int = 320) -> None:
        import viser

        self.scene, self.device, self.render_size = scene, torch.device(device), int(render_size)
        in_use = PortInUseError(f"--port: port {port} on {host} is in use (pick another with --port)")
        if port != 0 and not port_is_free(host, port):
            raise in_use
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; the CLI prints the URL
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if port != 0 and self.server.get_port() != port:  # taken in between: viser moved to the next port
            self._stop_server()
            raise in_use
        self.host, self.port = host, self.server.get_port()
        self.state = ViewState(parts=frozenset(scene.parts))
        self._handles: dict[str, tuple[str, object]] = {}
        self._lock = threading.RLock()
        self._syncing = False  # set while the panel is updated from Python: its callbacks then do nothing
        self._render_request = threading.Condition()
        self._pending = None
        self._stopping = False
        self.frames = 0
        self.last_frame_ms: float | None = None
        self._device_gaussians = None
        self._device_sky = None if scene.sky is None else scene.sky.to(self.device)  # moved once, not per frame
        try:
            self._setup_view()
            self._build_gui()
            self.set_state(self.state)
        except BaseException:
            self._stop_server()
            raise
        self._worker = threading.Thread(target=self._render_loop, name="focusgs-view-render", daemon=True)
        self._worker.start()
        self.server.on_client_connect(self._on_connect)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    # ---------------------------------------------------------------------------------------- scene
    def _setup_view(self) -> None:
        self.server.scene.set_up_direction("+z")
        self.server.scene.world_axes.visible = False
        position, look_at = initial_view(self.scene)
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(look_at)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def set_state(self, state: ViewState | None = None, **changes) -> ViewState:
        """Show ``state`` (or the current state with ``changes``, e.g. ``parts=...``); returns it."""
        state = dataclasses.replace(state or self.state, **changes)
        with self._lock:
            self.state = state
            layers = scene_layers(self.scene, state)
            wanted = {layer.name for layer in layers}
            with self.server.atomic():
                for name, (_, handle) in self._handles.items():
                    if name not in wanted:
                        handle.visible = False
                for layer in layers:
                    self._show(layer)
            self._device_gaussians = None
            self._sync_gui(state)
        self._request_render_all()
        return state

    def _show(self, layer: Layer) -> None:
        old = self._handles.get(layer.name)
        if old is not None and old[0] == layer.variant:
            old[1].visible = True
            return
        add = self.server.scene
        d = layer.data
        if layer.kind == "splats":
            handle = add.add_gaussian_splats(layer.name, **d)
        elif layer.kind == "frustum":
            handle = add.add_camera_frustum(layer.name, d["fov"], d["aspect"], scale=d["scale"], color=d["color"],
                                            image=d["image"], wxyz=d["wxyz"], position=d["position"],
                                            thickness=0.03)
        elif layer.kind == "segments":
            handle = add.add_line_segments(layer.name, d["points"], d["colors"], thickness=1.5,
                                           thickness_units="screen")
        elif layer.kind == "points":
            handle = add.add_point_cloud(layer.name, d["points"], d["colors"], point_size=0.12,
                                         point_shape="circle", precision="float32")
        else:
            raise ValueError(f"layer {layer.name}: unknown kind {layer.kind!r}")
        self._handles[layer.name] = (layer.variant, handle)

    # ------------------------------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui, scene = self.server.gui, self.scene
        gui.configure_theme(control_width="medium", show_logo=False, show_share_button=False)
        gui.main_panel.dock_right()
        counts = ", ".join(f"{PART_LABELS[p]} {g.count:,}" for p, g in scene.parts.items())
        gui.add_markdown(f"**{scene.title or 'reconstruction'}**  \n{counts}")
        self._part_boxes = {}
        with gui.add_folder("Gaussians"):
            for part in scene.parts:
                box = gui.add_checkbox(PART_LABELS[part], initial_value=True)
                box.on_update(lambda _e, p=part, b=box: self._from_gui(self._toggle_part, p, b.value))
                self._part_boxes[part] = box
            self._color = gui.add_dropdown("colour by", [c.value for c in ColorBy], initial_value=ColorBy.RGB.value)
            self._color.on_update(lambda _e: self._from_gui(self.set_state, color_by=ColorBy(self._color.value)))
        self._extra_boxes = {}
        with gui.add_folder("Inputs and queries"):
            for key, label, present in (("cameras", "input cameras", scene.cameras is not None),
                                        ("segments", "ray segments", scene.segments is not None),
                                        ("queries", "sampled queries", scene.queries is not None)):
                if present:
                    box = gui.add_checkbox(label, initial_value=True)
                    box.on_update(lambda _e, k=key, b=box: self._from_gui(self.set_state, **{k: b.value}))
                    self._extra_boxes[key] = box
        with gui.add_folder("Rasterizer (focusgs_warp.ops.rasterize)"):
            self._mode = gui.add_dropdown("show", [m.value for m in RenderMode], initial_value=RenderMode.RGB.value)
            self._mode.on_update(lambda _e: self._request_render_all())
            if scene.sky is not None:
                box = gui.add_checkbox("sky behind the Gaussians", initial_value=True)
                box.on_update(lambda _e, b=box: self._from_gui(self.set_state, sky=b.value))
                self._extra_boxes["sky"] = box
            self._image = gui.add_image(np.zeros((9, 16, 3), np.uint8), label="this viewpoint", format="jpeg")
            self._timing = gui.add_markdown("waiting for the browser's camera ...")

    def _from_gui(self, fn, *args, **kwargs) -> None:
        if not self._syncing:
            fn(*args, **kwargs)

    def _toggle_part(self, part, on: bool) -> None:
        parts = set(self.state.parts)
        (parts.add if on else parts.discard)(part)
        self.set_state(parts=frozenset(parts))

    def _sync_gui(self, state: ViewState) -> None:
        """Keep the panel in step with a state set from Python (set_state)."""
        self._syncing = True
        try:
            self._sync_boxes(state)
        finally:
            self._syncing = False

    def _sync_boxes(self, state: ViewState) -> None:
        for part, box in getattr(self, "_part_boxes", {}).items():
            if box.value != (part in state.parts):
                box.value = part in state.parts
        for key, box in getattr(self, "_extra_boxes", {}).items():
            if box.value != getattr(state, key):
                box.value = getattr(state, key)
        color = getattr(self, "_color", None)
        if color is not None and color.value != state.color_by.value:
            color.value = state.color_by.value

    # ------------------------------------------------------------------------------------ rendering
    def _on_connect(self, client) -> None:
        client.camera.on_update(lambda cam: self._request_render(cam))
        self._request_render(client.camera)

    def _request_render_all(self) -> None:
        for client in self.server.get_clients().values():
            self._request_render(client.camera)

    def _request_render(self, camera) -> None:
        with self._render_request:
            self._pending = (np.array(camera.wxyz), np.array(camera.position), float(camera.fov),
                             float(camera.aspect))
            self._render_request.notify()

    def _render_loop(self) -> None:
        while True:
            with self._render_request:
                while self._pending is None and not self._stopping:
                    self._render_request.wait()
                if self._stopping:
                    return
                wxyz, position, fov, aspect = self._pending
                self._pending = None
            try:
                self._render_once(wxyz, position, fov, aspect)
            except Exception as e:  # noqa: BLE001 - show the failure in the page, keep serving
                self._timing.content = f"render failed: {type(e).__name__}: {e}"

    def _render_once(self, wxyz, position, fov, aspect) -> None:
        with self._lock:
            if self._device_gaussians is None:
                g = visible_gaussians(self.scene, self.state)
                self._device_gaussians = None if g is None else g.to(self.device)
            gaussians = self._device_gaussians
        width, height = panel_size(aspect, self.render_size)
        viewmat, K = viewer_camera(wxyz, position, fov, width, height)
        sky = self._device_sky if self.state.sky else None
        frame = render_frame(gaussians, viewmat, K, width, height, RenderMode(self._mode.value), device=self.device,
                             sky=sky)
        self._image.image = frame.image
        self.frames += 1
        self.last_frame_ms = frame.milliseconds
        self._timing.content = (f"{frame.milliseconds:.0f} ms per frame on {self.device.type} "
                                f"({width}x{height}, {frame.count:,} Gaussians)")

    def stop(self) -> None:
        """Stop the render worker and the web server."""
        with self._render_request:
            self._stopping = True
            self._render_request.notify()
        self._worker.join(timeout=30)
        self._stop_server()

    def _stop_server(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):  # "(viser) Server stopped"
            self.server.stop()


def port_is_free(host: str, port: int) -> bool:
    """Whether nothing listens on ``host:port`` (bound the way asyncio servers bind: SO_REUSEADDR)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


__all__ = ["PortInUseError", "ViewerServer"]
