"""Off-screen rendering and atomic mp4 writing (sim/video.py)."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest

from planning.geometry import Circle
from sim.scene import DiffDriveSpec, build_mobile_scene
from sim.video import (
    FrameRenderer,
    Polyline,
    RenderingUnavailable,
    Segments,
    VideoWriter,
    ensure_gl,
)


@pytest.fixture(scope="module")
def scene():
    ensure_gl()
    obstacles = [
        Circle(center=(1 + 1.2 * k, 3.0 + (k % 2)), radius=0.4, velocity=(0.2, 0.0))
        for k in range(4)
    ]
    robots = [DiffDriveSpec("r0", 0.15, (-1.0, -1.0), 0.5, rgba=(0.9, 0.2, 0.2, 1.0))]
    return build_mobile_scene(robots, obstacles, (-2, 8, -2, 8), goals=[((7.0, 7.0), 0.4)])


@pytest.fixture(scope="module")
def renderer(scene):
    try:
        r = FrameRenderer(scene.render_model, 320, 240)
    except RenderingUnavailable as err:
        pytest.skip(f"no OpenGL: {err}")
    yield r
    r.close()


def test_one_second_video_has_30_nonblank_frames(scene, renderer, tmp_path):
    path = tmp_path / "run.mp4"
    scene.reset()
    trail = []
    with VideoWriter(path, scene.render_model, 320, 240, fps=30) as video:
        video.capture(scene.render_data())
        while scene.time < 1.0 - 1e-9 - 0.02:  # frames at k / 30 for t < 1 s
            scene.set_unicycle_command(0, 1.0, 0.5)
            scene.step(10)
            trail.append(scene.robot_pose(0)[:2])
            video.capture(scene.render_data(), [Polyline(np.array(trail), rgba=(0, 0, 1, 1))])
        assert not path.exists()  # only the temporary file exists while writing
    assert video.frames_written == 30
    frames = imageio.mimread(path, format="FFMPEG")
    assert len(frames) == 30
    assert frames[0].shape == (240, 320, 3)
    assert all(np.asarray(f).std() > 10.0 for f in frames)
    # The obstacles move, so the first and last frames differ.
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mp4"]


def test_polylines_and_segments_change_pixels(scene, renderer):
    scene.reset()
    plain = renderer.render(scene.render_data())
    line = Polyline(np.array([[-1.5, 7.0], [7.5, 7.0], [7.5, -1.5]]), rgba=(1, 0, 1, 1), width=3)
    with_line = renderer.render(scene.render_data(), [line])
    changed = np.any(plain != with_line, axis=2)
    assert changed.sum() > 300  # two long lines, ~300 px each at 3 px width
    magenta = (with_line[..., 0] > 200) & (with_line[..., 1] < 60) & (with_line[..., 2] > 200)
    assert magenta.sum() > 200
    tree = Segments(np.zeros((50, 2)), np.random.default_rng(0).uniform(-2, 8, (50, 2)))
    assert np.any(renderer.render(scene.render_data(), [tree]) != plain)
    # Rendering without overlays again gives back the plain frame: nothing is left behind.
    np.testing.assert_array_equal(renderer.render(scene.render_data()), plain)


def test_long_polyline_is_subsampled_keeping_the_ends():
    points = np.c_[np.linspace(0, 1, 10_001), np.zeros(10_001)]
    line = Polyline(points, max_segments=100)
    assert line.segments.shape == (100, 2, 3)
    np.testing.assert_allclose(line.segments[0, 0], [0, 0, 0.01])
    np.testing.assert_allclose(line.segments[-1, 1], [1, 0, 0.01])


def test_no_file_left_when_writer_raises(scene, renderer, tmp_path):
    path = tmp_path / "broken.mp4"
    with pytest.raises(KeyError):
        with VideoWriter(path, scene.render_model) as video:
            for _ in range(5):
                video.add_frame(scene.render_data())
            raise KeyError("simulated failure")
    assert list(tmp_path.iterdir()) == []


def test_missing_gl_raises_rendering_unavailable(scene, monkeypatch):
    import sim.video as video

    def broken(*args, **kwargs):
        raise RuntimeError("no display")

    monkeypatch.setattr(video.mujoco, "Renderer", broken)
    monkeypatch.setattr(video, "_bind_gl_context", lambda backend: None)
    with pytest.raises(RenderingUnavailable, match="no OpenGL backend"):
        FrameRenderer(scene.render_model)


def test_frames_show_the_robot_drawn_from_the_full_model(scene, renderer):
    """The stepped model has no visual geoms; frames come from render_model posed by
    render_data, so the (red) robot is drawn."""
    scene.reset()
    img = renderer.render(scene.render_data()).astype(int)
    red = (img[..., 0] > 160) & (img[..., 1] < 110) & (img[..., 2] < 110)
    assert red.sum() > 5
