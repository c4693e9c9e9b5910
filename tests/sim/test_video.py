"""Off-screen rendering and atomic mp4 writing (sim/video.py)."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest

from cbfrrt.planning.geometry import Circle
from cbfrrt.sim.mobile.scene import DiffDriveSpec, build_mobile_scene
from cbfrrt.sim.video import (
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


def test_simplified_polyline_stays_within_tolerance_and_keeps_the_ends():
    from cbfrrt.control.reference import distance_to_polyline
    from cbfrrt.sim.video import simplify

    t = np.linspace(0, 6, 2001)
    pts = np.column_stack([t, np.sin(t) + 0.3 * np.sign(np.sin(3 * t))])  # curves and jumps
    for tol in (0.001, 0.01, 0.1):
        kept = simplify(pts, tol)
        assert len(kept) < len(pts)
        np.testing.assert_array_equal(kept[[0, -1]], pts[[0, -1]])
        assert distance_to_polyline(pts, kept).max() <= tol + 1e-12
    line = Polyline(pts, tolerance=0.01)
    assert len(line.segments) == len(simplify(pts, 0.01)) - 1


def test_no_file_left_when_writer_raises(scene, renderer, tmp_path):
    path = tmp_path / "broken.mp4"
    with pytest.raises(KeyError):
        with VideoWriter(path, scene.render_model) as video:
            for _ in range(5):
                video.add_frame(scene.render_data())
            raise KeyError("simulated failure")
    assert list(tmp_path.iterdir()) == []


def test_missing_gl_raises_rendering_unavailable(scene, monkeypatch):
    import cbfrrt.sim.video as video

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


# --------------------------------------------------------------------------- legibility
def _pixel_of(model, width, height, x, y):
    """(row, col) of world point (x, y) in a frame of the orthographic camera ``top``, and
    pixels per metre (fovy is the visible height in metres)."""
    import mujoco

    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "top")
    cx, cy = model.cam_pos[cam][:2]
    scale = height / model.cam_fovy[cam]
    return height / 2 - (y - cy) * scale, width / 2 + (x - cx) * scale, scale


def _mobile_scenarios():
    from cbfrrt.experiments import scenario

    return [n for n in scenario.available()
            if scenario.load(n).type == "mobile"]


@pytest.mark.parametrize("name", _mobile_scenarios())
def test_every_robot_is_at_least_8_pixels_across_at_the_scenario_video_size(name):
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.mobile.execute import build_scene

    scn = scenario.load(name)
    scene = build_scene(scn)
    _, _, scale = _pixel_of(scene.render_model, scn.sim.video_width, scn.sim.video_height, 0, 0)
    for r in scn.robots:
        assert 2 * r.radius * scale >= 8.0, (name, r.name, 2 * r.radius * scale)


def test_four_robot_frame_shows_each_robot_in_its_plot_colour_with_heading_and_clock():
    """Rendered at four-robots-moving's video size: at each robot's projected position its
    plot.png colour covers a disc >= 8 px across, the heading mark is white on the side
    the robot faces (not behind), and the clock is stamped in the top-left corner only."""
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.artifacts.colours import rgb8, robot_hex
    from cbfrrt.experiments.artifacts.video import robot_marks
    from cbfrrt.experiments.mobile.execute import build_scene
    from cbfrrt.sim.video import clock_text, stamp_text

    scn = scenario.load("four-robots-moving")
    W, H = scn.sim.video_width, scn.sim.video_height
    scene = build_scene(scn)
    scene.reset()
    poses = [(-0.5, 6.0, 0.0), (6.5, 6.0, np.pi / 2), (6.0, -0.5, np.pi), (0.0, 0.0, -np.pi / 2)]
    for i, (x, y, yaw) in enumerate(poses):
        scene.set_robot_pose(i, x, y, yaw)
    radii = [r.radius for r in scn.robots]
    try:
        r = FrameRenderer(scene.render_model, W, H)
    except RenderingUnavailable as err:
        pytest.skip(f"no OpenGL: {err}")
    with r:
        plain = r.render(scene.render_data(), robot_marks(poses, radii)).astype(int)
        img = r.render(scene.render_data(), robot_marks(poses, radii), clock_text(12.34)).astype(int)
    rows, cols = np.mgrid[0:H, 0:W]
    for i, ((x, y, yaw), rad) in enumerate(zip(poses, radii, strict=True)):
        row, col, scale = _pixel_of(scene.render_model, W, H, x, y)
        near = (rows - row) ** 2 + (cols - col) ** 2 <= (2 * rad * scale) ** 2
        colour = np.abs(img - np.array(rgb8(robot_hex(i)))).max(axis=2) <= 40
        mask = near & colour
        assert mask.any(), f"robot{i}: no pixel of its colour near its position"
        across = (cols[mask].max() - cols[mask].min() + 1, rows[mask].max() - rows[mask].min() + 1)
        assert min(across) >= 8, (i, across)
        assert abs(rows[mask].mean() - row) < 2.5 and abs(cols[mask].mean() - col) < 2.5
        ahead = (round(row - 0.6 * rad * scale * np.sin(yaw)),
                 round(col + 0.6 * rad * scale * np.cos(yaw)))
        behind = (round(row + 0.6 * rad * scale * np.sin(yaw)),
                  round(col - 0.6 * rad * scale * np.cos(yaw)))
        # white and at least 3 px wide across the heading (the model's own marker is ~1.4 px)
        side = (round(-np.cos(yaw)), round(-np.sin(yaw)))  # (row, col) step across it
        for k in (-1, 0, 1):
            px = (ahead[0] + k * side[0], ahead[1] + k * side[1])
            assert img[px].min() > 200, f"robot{i}: no white heading mark ahead at {px}"
        assert colour[behind], f"robot{i}: behind its centre is not its colour"
    box_h, box_w = stamp_text(np.zeros((H, W, 3), np.uint8), clock_text(12.34))
    changed = np.any(img != plain, axis=2)
    assert changed[:box_h, :box_w].any() and not changed[box_h:].any() and not changed[:, box_w:].any()
    assert (img[:box_h, :box_w].min(axis=2) > 220).sum() > 20  # white glyph pixels


def test_geoms_hidden_under_the_chassis_do_not_change_the_top_view():
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.mobile.execute import build_scene, hide_under_chassis

    scene = build_scene(scenario.load("four-robots-moving"))
    scene.reset()
    for i, yaw in enumerate([0.3, 1.2, 2.5, -2.0]):
        x, y, _ = scene.robot_pose_list()[i]
        scene.set_robot_pose(i, x, y, yaw)
    model = scene.render_model
    ids = hide_under_chassis(model)
    assert len(ids) == 4 * 4
    try:
        r = FrameRenderer(model, 640, 640)
    except RenderingUnavailable as err:
        pytest.skip(f"no OpenGL: {err}")
    with r:
        hidden = r.render(scene.render_data())
        model.geom_rgba[ids, 3] = 1.0
        shown = r.render(scene.render_data())
    np.testing.assert_array_equal(hidden, shown)


@pytest.mark.parametrize("n", [4, 64])
def test_many_robot_overlays_stay_legible(n):
    """Above MANY_ROBOTS robots: planned paths thinner and paler, trails of the last
    TRAIL_FRAMES periods only; four robots keep the full trails and 3 px paths."""
    from types import SimpleNamespace

    from cbfrrt.experiments.artifacts import video as v

    path = np.column_stack([np.linspace(0, 5, 50), np.zeros(50)])
    plans = [SimpleNamespace(result=SimpleNamespace(success=True, path_x=path,
                                                    tree=SimpleNamespace(edge_states=[])))
             for _ in range(n)]
    lines = v.static_overlays(plans)
    xy = np.cumsum(np.full((400, n, 2), 0.01), axis=0)
    trails = v.trails(xy)
    many = n > v.MANY_ROBOTS
    assert all(p.width == (1.5 if many else 3.0) for p in lines)
    assert all((p.rgba[3] < 1.0) == many for p in lines)
    assert all(len(tr.points) == (v.TRAIL_FRAMES if many else 400) for tr in trails)
