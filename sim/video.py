"""Off-screen rendering of a scene with line overlays, and atomic H.264 video writing.

``MUJOCO_GL`` is set before ``mujoco`` loads by the CLI and the public entry points
(:func:`cbfrrt.sim.gl.ensure_gl`); if ``mujoco`` was imported earlier with another
backend the renderer binds an EGL or OSMesa context itself, and when nothing works
raises :class:`RenderingUnavailable` with each backend's error. Overlays (plans, tree
edges, trails) are ``mjvGeom`` lines added after ``update_scene``, so robots and obstacles
hide them; long polylines are subsampled to
``max_segments`` (each line is a draw call). The clock (``clock=True``) is stamped into the
finished frame, top left.
"""

from __future__ import annotations

import functools
import math
import os
import uuid
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import imageio.v2 as imageio
import imageio_ffmpeg
import mujoco
import numpy as np

from cbfrrt.sim.gl import ensure_gl, gl_backend, has_display  # noqa: F401 (public here too)

_FALLBACK_BACKENDS = ("egl", "osmesa")
_LINE = mujoco.mjtGeom.mjGEOM_LINE
_CAPSULE = mujoco.mjtGeom.mjGEOM_CAPSULE
_Z3 = np.zeros(3)
_EYE3 = np.eye(3).ravel()


class RenderingUnavailable(RuntimeError):
    """No OpenGL backend could create an off-screen MuJoCo context."""


def _as_points(points, z: float, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=float)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (K, 2) or (K, 3), got {arr.shape}")
    if arr.shape[1] == 2:
        arr = np.column_stack([arr, np.full(len(arr), float(z))])
    return arr


def _subsample(n: int, max_count: int) -> np.ndarray:
    """At most ``max_count`` evenly spread indices of ``range(n)``, first and last included."""
    if n <= max_count:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_count).round().astype(int))


def simplify(points: np.ndarray, tolerance: float) -> np.ndarray:
    """Ramer-Douglas-Peucker: the fewest of ``points`` (K, D), ends kept, such that every
    dropped point lies within ``tolerance`` of the chord that replaces it."""
    n = len(points)
    if n < 3:
        return points
    keep = np.zeros(n, bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b <= a + 1:
            continue
        d = points[b] - points[a]
        q = points[a + 1 : b] - points[a]
        dd = float(d @ d)
        if dd > 0.0:  # distance to the chord's line (the chord for projections inside it)
            u = np.clip(q @ d / dd, 0.0, 1.0)
            dist = np.linalg.norm(q - u[:, None] * d, axis=1)
        else:
            dist = np.linalg.norm(q, axis=1)
        k = int(np.argmax(dist))
        if dist[k] > tolerance:
            m = a + 1 + k
            keep[m] = True
            stack += [(a, m), (m, b)]
    return points[keep]


@dataclass(frozen=True)
class Polyline:
    """A path drawn through ``points`` ((K, 2) at height ``z``, or (K, 3)) [m, world frame].

    ``width`` is in pixels for ``style="line"`` and is the radius in metres for
    ``style="capsule"`` (solid, but about 20 times dearer to draw).  With ``tolerance`` > 0
    [m] the points are first simplified (:func:`simplify`: no drawn point moves more than
    that); then at most ``max_segments`` segments are drawn, longer polylines subsampled,
    keeping both ends.  Rows with NaN are dropped.
    """

    points: np.ndarray
    rgba: tuple[float, float, float, float] = (0.9, 0.1, 0.1, 1.0)
    width: float = 2.0
    z: float = 0.01
    style: str = "line"
    max_segments: int = 400
    tolerance: float = 0.0
    segments: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = _as_points(self.points, self.z, "points")
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if self.tolerance > 0:
            pts = simplify(pts, self.tolerance)
        pts = pts[_subsample(len(pts), self.max_segments + 1)]
        object.__setattr__(self, "segments", np.stack([pts[:-1], pts[1:]], axis=1))
        _check_style(self.style, self.rgba)


@dataclass(frozen=True)
class Segments:
    """Independent segments ``starts[i] -> ends[i]`` ((N, 2) or (N, 3) each), e.g. tree edges.

    Same drawing parameters as :class:`Polyline`; beyond ``max_segments`` an evenly spread
    subset is drawn.
    """

    starts: np.ndarray
    ends: np.ndarray
    rgba: tuple[float, float, float, float] = (0.2, 0.6, 0.2, 0.8)
    width: float = 1.0
    z: float = 0.005
    style: str = "line"
    max_segments: int = 3000
    segments: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        a = _as_points(self.starts, self.z, "starts")
        b = _as_points(self.ends, self.z, "ends")
        if a.shape != b.shape:
            raise ValueError(f"starts and ends differ in shape: {a.shape} vs {b.shape}")
        seg = np.stack([a, b], axis=1)
        seg = seg[np.all(np.isfinite(seg), axis=(1, 2))]
        object.__setattr__(self, "segments", seg[_subsample(len(seg), self.max_segments)])
        _check_style(self.style, self.rgba)


def _check_style(style: str, rgba) -> None:
    if style not in ("line", "capsule"):
        raise ValueError(f"style must be 'line' or 'capsule', got {style!r}")
    if len(rgba) != 4:
        raise ValueError(f"rgba must have 4 components, got {rgba}")


Overlay = Polyline | Segments


def _bind_gl_context(backend: str) -> None:
    """Make ``mujoco.Renderer`` use ``backend`` even if ``mujoco`` was imported with another."""
    from mujoco.rendering.classic import gl_context

    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        raise ValueError(backend)
    gl_context.GLContext = GLContext


def _bound_backend() -> str | None:
    """Backend of the GL context class ``mujoco.Renderer`` will use ('egl', 'glfw', ...)."""
    from mujoco.rendering.classic import gl_context

    cls = getattr(gl_context, "GLContext", None)
    return None if cls is None else cls.__module__.rsplit(".", 1)[-1]


def gl_attempts(requested: str) -> list[str | None]:
    """The backends to try in turn (None: the one bound at import, tried only when
    ``requested`` is not EGL or OSMesa). A GLFW context attempted without a display
    fails and makes the process abort at exit (libc++abi), so it is never tried then."""
    if requested in _FALLBACK_BACKENDS:
        return [requested] + [b for b in _FALLBACK_BACKENDS if b != requested]
    bound = _bound_backend()
    usable = bound is not None and (bound != "glfw" or has_display())
    return ([None] if usable else []) + list(_FALLBACK_BACKENDS)


def _new_renderer(model: mujoco.MjModel, height: int, width: int, max_geom: int):
    errors, tried = [], []
    for backend in gl_attempts(ensure_gl()):
        if backend is not None:
            if backend in tried:
                continue
            try:
                _bind_gl_context(backend)
            except Exception as err:  # noqa: BLE001
                errors.append(f"{backend}: {err!r}")
                continue
        tried.append(_bound_backend())
        try:
            return mujoco.Renderer(model, height, width, max_geom=max_geom)
        except ValueError:
            raise  # frame larger than the model's offscreen buffer: a usage error, not GL
        except Exception as err:  # noqa: BLE001 - GL failures surface as many exception types
            errors.append(f"{tried[-1]}: {err!r}")
    raise RenderingUnavailable(
        "no OpenGL backend could create an off-screen context (set MUJOCO_GL=egl or osmesa "
        "before importing mujoco; EGL needs libEGL, OSMesa needs libOSMesa):\n  "
        + "\n  ".join(errors)
    )


class FrameRenderer:
    """Renders ``(height, width, 3)`` uint8 frames of ``model`` from a named camera.

    ``max_overlay_geoms`` bounds the overlay lines per frame (beyond it they are dropped with
    a warning).  Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        width: int = 320,
        height: int = 240,
        camera: str = "top",
        max_overlay_geoms: int = 10_000,
    ) -> None:
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise ValueError(f"model has no camera named {camera!r}")
        self.camera = camera
        self.width, self.height = int(width), int(height)
        # Room for the model's own geoms (update_scene adds about one per geom) plus overlays.
        self._renderer = _new_renderer(
            model, self.height, self.width, model.ngeom + 100 + int(max_overlay_geoms)
        )
        self._geoms = self._renderer.scene.geoms  # tuple of views; built once, it is costly
        self._frame = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._warned = False

    def render(self, data: mujoco.MjData, overlays: Iterable[Overlay] = (),
               text: str | None = None) -> np.ndarray:
        """The current frame with ``overlays`` drawn into the scene and ``text`` stamped in
        the top-left corner (a new array)."""
        self._renderer.update_scene(data, camera=self.camera)
        self._draw(overlays)
        self._renderer.render(out=self._frame)
        frame = self._frame.copy()
        if text:
            stamp_text(frame, text)
        return frame

    def _draw(self, overlays: Iterable[Overlay]) -> None:
        scene, geoms = self._renderer.scene, self._geoms
        n, cap = scene.ngeom, scene.maxgeom
        init, connect = mujoco.mjv_initGeom, mujoco.mjv_connector
        for overlay in overlays:
            kind = _LINE if overlay.style == "line" else _CAPSULE
            rgba = np.asarray(overlay.rgba, dtype=np.float32)
            width = float(overlay.width)
            segments = overlay.segments
            if n + len(segments) > cap:
                if not self._warned:
                    warnings.warn(f"overlay geoms exceed the renderer's {cap}; rest dropped",
                                  stacklevel=3)  # fmt: skip
                    self._warned = True
                segments = segments[: cap - n]
            for a, b in segments:
                geom = geoms[n]
                init(geom, kind, _Z3, _Z3, _EYE3, rgba)
                connect(geom, kind, width, a, b)
                n += 1
        scene.ngeom = n

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@functools.lru_cache(maxsize=8)
def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def text_size(frame_height: int) -> int:
    """Font size [px] of stamped text: 1/32 of the frame height, at least 10 px."""
    return max(10, round(frame_height / 32))


def stamp_text(frame: np.ndarray, text: str, size: int | None = None) -> tuple[int, int]:
    """Write ``text`` in white on a darkened box into the top-left corner of ``frame``
    ``(H, W, 3)`` uint8, in place; returns the box's ``(height, width)`` in pixels."""
    from PIL import Image, ImageDraw

    H, W = frame.shape[:2]
    size = size or text_size(H)
    font = _font(size)
    _, _, right, bottom = font.getbbox(text)
    pad = max(2, size // 4)
    h, w = min(H, bottom + 2 * pad), min(W, right + 2 * pad)
    box = Image.new("L", (w, h), 0)
    ImageDraw.Draw(box).text((pad, pad), text, fill=255, font=font)
    alpha = np.asarray(box, dtype=np.float32)[:, :, None] * (1.0 / 255.0)
    region = frame[:h, :w].astype(np.float32) * 0.3  # the backdrop: 30 % of the scene
    frame[:h, :w] = (region + (255.0 - region) * alpha).astype(np.uint8)
    return h, w


class VideoWriter:
    """H.264 mp4 of a simulation, written atomically.

    Frames go to a hidden temporary file beside ``path`` through imageio's ffmpeg plugin
    (the ffmpeg binary of the ``imageio-ffmpeg`` wheel); leaving the ``with`` block normally
    renames it to ``path``, an exception deletes it, so ``path`` is never half-written.

    Example::

        with VideoWriter("run.mp4", scene.render_model) as video:
            while scene.time < T:
                scene.step(10)
                video.capture(scene.render_data(), [Polyline(path_xy, rgba=(0, 0, 1, 1))])
    """

    def __init__(
        self,
        path: str | os.PathLike,
        model: mujoco.MjModel,
        width: int = 320,
        height: int = 240,
        fps: float = 30.0,
        camera: str = "top",
        quality: float = 6.0,
        max_overlay_geoms: int = 10_000,
        clock: bool = False,
    ) -> None:
        """``clock``: stamp ``t = <data.time> s`` into the top-left corner of every frame."""
        if width % 2 or height % 2:
            raise ValueError(f"H.264 (yuv420p) needs even frame sizes, got {width}x{height}")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.path = Path(path)
        self.model = model
        self.width, self.height, self.fps, self.camera = int(width), int(height), float(fps), camera
        self.quality = float(quality)
        self.max_overlay_geoms = int(max_overlay_geoms)
        self.clock = bool(clock)
        self.frames_written = 0
        self._tmp = self.path.with_name(f".{self.path.stem}.{uuid.uuid4().hex[:8]}.tmp.mp4")
        self._renderer: FrameRenderer | None = None
        self._writer = None

    def __enter__(self) -> VideoWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._renderer = FrameRenderer(
            self.model, self.width, self.height, self.camera, self.max_overlay_geoms
        )
        try:
            imageio_ffmpeg.get_ffmpeg_exe()  # the wheel's binary; raises if missing
            self._writer = imageio.get_writer(
                self._tmp, format="FFMPEG", mode="I", fps=self.fps, codec="libx264",
                pixelformat="yuv420p", quality=self.quality, macro_block_size=2,
                # "fatal": a run stopped by a signal mid-frame leaves ffmpeg a partial
                # frame, and its error lines would follow the run's one-line message
                ffmpeg_log_level="fatal",
                # one encoder thread: the encoder runs beside the control loop and leaves
                # it a core of a two-core machine
                ffmpeg_params=["-preset", "fast", "-threads", "1"],
            )  # fmt: skip
        except BaseException:
            self._renderer.close()
            raise
        return self

    def add_frame(self, data: mujoco.MjData, overlays: Iterable[Overlay] = (), repeat: int = 1):
        """Render the current state once and append it ``repeat`` times; returns the frame."""
        if self._writer is None or self._renderer is None:
            raise RuntimeError("VideoWriter must be used inside a with block")
        frame = self._renderer.render(data, overlays, clock_text(data.time) if self.clock else None)
        for _ in range(int(repeat)):
            self._writer.append_data(frame)
        self.frames_written += int(repeat)
        return frame

    def frames_due(self, t: float) -> int:
        """Frames still missing so that frames ``0 .. floor(t * fps)`` (times ``k / fps``) exist."""
        return max(0, math.floor(t * self.fps + 1e-6) + 1 - self.frames_written)

    def capture(self, data: mujoco.MjData, overlays: Iterable[Overlay] = ()) -> int:
        """Append the frames due at ``data.time`` (the latest state stands in for each).

        Call it after every control step: the video then runs at sim time, ``fps`` frames per
        simulated second.  Returns the number of frames appended.
        """
        due = self.frames_due(data.time)
        if due:
            self.add_frame(data, overlays, repeat=due)
        return due

    def __exit__(self, exc_type, exc, tb) -> None:
        writer, self._writer = self._writer, None
        try:
            if writer is not None:
                try:
                    writer.close()
                except Exception:
                    if exc_type is None:
                        raise
            if exc_type is None:
                if self.frames_written == 0:
                    raise RuntimeError(f"no frames were written to {self.path}")
                os.replace(self._tmp, self.path)
        finally:
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None
            if self._tmp.exists():
                self._tmp.unlink()


def clock_text(t: float) -> str:
    return f"t = {t:6.2f} s"


def render_frame(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    overlays: Sequence[Overlay] = (),
    width: int = 640,
    height: int = 480,
    camera: str = "top",
    text: str | None = None,
) -> np.ndarray:
    """One ``(height, width, 3)`` uint8 image (opens and closes a renderer: for stills only)."""
    count = sum(len(o.segments) for o in overlays)
    with FrameRenderer(model, width, height, camera, max_overlay_geoms=count) as renderer:
        return renderer.render(data, overlays, text)


__all__ = [
    "FrameRenderer",
    "Overlay",
    "Polyline",
    "RenderingUnavailable",
    "Segments",
    "VideoWriter",
    "clock_text",
    "ensure_gl",
    "gl_backend",
    "has_display",
    "render_frame",
    "simplify",
    "stamp_text",
    "text_size",
]
