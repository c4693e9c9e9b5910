"""What users look at: the Rerun layout in every recording, figure legends off the data,
the mobile figures' time panels, the display check of ``cbfrrt view``
(tests/experiments/test_view_cli.py runs the command)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from cbfrrt.experiments.cli import main  # noqa: E402
from cbfrrt.experiments.view import has_display, viewer_binary  # noqa: E402


def _run(tmp_path_factory, name, *flags):
    out = tmp_path_factory.mktemp(name) / "run"
    assert main(["run", name, "--out", str(out), "--no-video", "-q", *flags]) == 0
    return out


@pytest.fixture(scope="module")
def four_robots(tmp_path_factory):
    return _run(tmp_path_factory, "four-robots-moving")


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    return _run(tmp_path_factory, "two-link-arm")


def _read(rrd: Path):
    """(views, time panel timeline, {entity path: timelines}) of a recording file."""
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    (bp_store,) = reader.blueprints()
    views, contents, timeline = {}, {}, None
    for chunk in reader.stream(store=bp_store).collect().stream():
        batch = chunk.to_record_batch()
        cols = {n: batch.column(n).to_pylist()[-1] for n in batch.schema.names if ":" in n}
        path = chunk.entity_path
        if "ViewBlueprint:class_identifier" in cols:
            views.setdefault(path, {}).update(
                kind=cols["ViewBlueprint:class_identifier"][0],
                name=cols["ViewBlueprint:display_name"][0],
                origin=cols["ViewBlueprint:space_origin"][0])
        if "ViewContents:query" in cols:
            contents[path.rsplit("/", 1)[0]] = cols["ViewContents:query"]
        if "TimePanelBlueprint:timeline" in cols:
            timeline = cols["TimePanelBlueprint:timeline"][0]
    for path, q in contents.items():
        views[path]["contents"] = q
    entities: dict[str, set] = {}
    for chunk in reader.stream().collect().stream():
        entities.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return list(views.values()), timeline, entities


def _shows(view, entities) -> set[str]:
    """Entity paths a view's (``$origin/**`` or ``/prefix/**``) contents pick up."""
    out = set()
    for q in view["contents"]:
        prefix = q.replace("$origin", view["origin"].rstrip("/")).removesuffix("/**")
        out |= {e for e in entities if e == prefix or e.startswith(prefix.rstrip("/") + "/")}
    return out


def _verify(rrd: Path) -> None:
    proc = subprocess.run([viewer_binary(), "rrd", "verify", str(rrd)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_mobile_recording_carries_its_layout(four_robots):
    rrd = four_robots / "recording.rrd"
    _verify(rrd)
    views, timeline, entities = _read(rrd)
    assert timeline == "sim_time"
    (world,) = [v for v in views if v["kind"] == "2D"]
    shown = _shows(world, entities)
    for robot in ("robot0", "robot3"):
        for part in ("plan", "pose", "heading", "trail", "mpc_horizon", "goal", "start"):
            assert f"/world/{robot}/{part}" in shown
    assert "/world/obstacles" in shown and any("/tree/edge_" in e for e in shown)
    series = {v["origin"]: v for v in views if v["kind"] == "TimeSeries"}
    for robot in ("robot0", "robot1", "robot2", "robot3"):
        for origin in (f"/barriers/{robot}/executed", f"/clearance/{robot}", f"/command/{robot}",
                       f"/mpc/{robot}", f"/barriers/{robot}/plan"):
            assert origin in series, origin
            assert _shows(series[origin], entities), f"{origin} shows nothing"
    assert {"/clearance/robot0/obstacles", "/clearance/robot0/robots"} <= _shows(
        series["/clearance/robot0"], entities)
    # scrubbing sim_time: the trees, plans and obstacles are on it (not only on iteration);
    # scrubbing path_time: the planned pose moves and the planned barriers show
    assert "sim_time" in entities["/world/robot0/tree/edge_0"]
    assert {"iteration", "path_time", "sim_time"} <= entities["/world/robot0/plan"]
    assert {"sim_time", "path_time"} <= entities["/world/obstacles"]
    assert "path_time" in entities["/world/robot0/plan_pose"]
    assert "/world" in entities  # the y-up transform of the 2-D view


def test_plan_only_recording_opens_on_path_time(tmp_path_factory):
    out = _run(tmp_path_factory, "single-robot", "--plan-only")
    _verify(out / "recording.rrd")
    views, timeline, entities = _read(out / "recording.rrd")
    assert timeline == "path_time"
    origins = {v["origin"] for v in views if v["kind"] == "TimeSeries"}
    assert origins == {"/barriers/robot0/plan"}


def test_arm_recording_carries_its_layout(arm):
    rrd = arm / "recording.rrd"
    _verify(rrd)
    views, timeline, entities = _read(rrd)
    assert timeline == "sim_time"
    (space,) = [v for v in views if v["kind"] == "3D"]
    assert {"/world/arm/links", "/world/obstacles", "/world/arm/ee_plan"} <= _shows(space, entities)
    (cspace,) = [v for v in views if v["kind"] == "2D"]
    assert {"/cspace/obstacles", "/cspace/plan", "/cspace/configuration"} <= _shows(cspace,
                                                                                    entities)
    assert {"path_time", "sim_time"} <= entities["/cspace/configuration"]
    series = {v["origin"]: v for v in views if v["kind"] == "TimeSeries"}
    assert {"/joints", "/barriers/executed", "/clearance", "/joints/plan", "/barriers/plan"} <= set(
        series)
    assert all(_shows(v, entities) for v in series.values())
    assert not any(e.startswith("/joints/plan") for e in _shows(series["/joints"], entities))


def _legend_clear_of_axes(fig) -> None:
    """No legend overlaps the data area of any axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    legends = [a.get_legend() for a in fig.axes if a.get_legend() is not None]
    assert legends
    for leg in legends:
        box = leg.get_window_extent(renderer)
        for ax in fig.axes:
            area = ax.get_window_extent(renderer)
            assert not box.overlaps(area), (leg.get_texts()[0].get_text(), ax.get_title())


def test_mobile_figure_legends_are_off_the_map_and_time_panels_show_barrier_and_clearance(
        four_robots, tmp_path):
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.mobile.plan import plan_all
    from cbfrrt.experiments.mobile.plots import plot_mobile

    scn = scenario.load("four-robots-moving")
    plans = plan_all(scn, 0)
    with np.load(four_robots / "trajectory.npz") as z:
        traj = {k: z[k] for k in z.files}
    fig = plot_mobile(tmp_path / "plot.png", scn, plans, traj)
    _legend_clear_of_axes(fig)
    ax_map, ax_h, ax_c = fig.axes
    # every start and goal lies inside the map's limits, so off the legend too
    for r in scn.robots:
        for p in (r.start, r.goal):
            assert ax_map.get_xlim()[0] < p[0] < ax_map.get_xlim()[1]
    # the smallest barrier value: planned and executed per robot; clearance: one per robot
    assert len(ax_h.get_lines()) == 2 * 4 + 1 and len(ax_c.get_lines()) == 4 + 1
    t = traj["t"]
    line = ax_c.get_lines()[0]
    np.testing.assert_array_equal(line.get_ydata(), traj["clearance_obstacles"][:, 0])
    h = plans[0].circle_barrier.values_batch(traj["robot_xy"][:, 0], t).min(axis=1)
    np.testing.assert_allclose(ax_h.get_lines()[1].get_ydata(), h)


def test_arm_figure_legend_is_off_the_configuration_space(arm, tmp_path):
    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.arm.plan import plan_arm
    from cbfrrt.experiments.arm.plots import plot_arm

    plan = plan_arm(scenario.load("two-link-arm"), 0)
    _legend_clear_of_axes(plot_arm(tmp_path / "plot.png", plan))


def test_has_display():
    assert not has_display({}, "linux")
    assert has_display({"DISPLAY": ":0"}, "linux")
    assert has_display({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert has_display({}, "darwin") and has_display({}, "win32")


def test_plan_only_moving_obstacles_move_on_path_time(tmp_path_factory):
    """Without execution, moving circles are still at c + v t on the plans' clock."""
    from rerun.chunk import RrdReader

    from cbfrrt.experiments import scenario

    out = _run(tmp_path_factory, "four-robots-moving", "--plan-only")
    circles = scenario.load("four-robots-moving").circles()
    c0 = np.array([c.center for c in circles])
    v = np.array([c.velocity for c in circles])
    moved = 0
    for chunk in RrdReader(out / "recording.rrd").stream().collect().stream():
        if chunk.entity_path.rstrip("/").endswith("world/obstacles") and \
                chunk.timeline_names == ["path_time"]:
            b = chunk.to_record_batch()
            times = b.column("path_time").to_pylist()
            for t, pos in zip(times, b.column("Points2D:positions").to_pylist(), strict=True):
                t = t.total_seconds() if hasattr(t, "total_seconds") else t * 1e-9
                np.testing.assert_allclose(np.array(pos), c0 + v * t, atol=1e-5)
                moved += t > 1.0
    assert moved > 10


def test_cbf_arm_recording_shows_the_filter(tmp_path_factory):
    """Under the CBF loop the recording has a "filter" tab: every barrier the filter held,
    when it was active, its command and reference (sim_time)."""
    out = _run(tmp_path_factory, "two-link-arm", "--set", "sim.controller=cbf")
    rrd = out / "recording.rrd"
    _verify(rrd)
    views, _, entities = _read(rrd)
    series = {v["origin"]: v for v in views if v["kind"] == "TimeSeries"}
    assert {"/filter/barriers", "/filter/active", "/filter"} <= set(series)
    assert "/filter/barriers/link2_collision/sphere3" in _shows(series["/filter/barriers"],
                                                                entities)
    assert "/filter/active" in _shows(series["/filter/active"], entities)
    assert {"/filter/command/theta1", "/filter/reference/theta2"} <= _shows(series["/filter"],
                                                                          entities)
    assert "sim_time" in entities["/filter/active"]


@pytest.mark.parametrize("n", [16, 64])
def test_many_robot_figure_summarises_its_legends_without_warnings(n, tmp_path):
    """16 and 64 robots: no warning (warnings are errors here, matplotlib's
    constrained-layout one included), legends of a few summary entries, off the axes."""
    import warnings
    from types import SimpleNamespace

    from cbfrrt.experiments import scenario
    from cbfrrt.experiments.mobile.plots import plot_mobile
    from tests.helpers import ring_scenario

    scn = scenario.load(str(ring_scenario(tmp_path, n)))
    t = np.linspace(0.0, 10.0, 60)
    plans, xy = [], []
    for r in scn.robots:
        s, g = np.array(r.start), np.array(r.goal)
        path = s + (g - s) * (t / t[-1])[:, None]
        xy.append(path)
        plans.append(SimpleNamespace(
            spec=r, priority=0,
            result=SimpleNamespace(success=True, path_x=path, path_t=t,
                                   tree=SimpleNamespace(edge_states=[path])),
            circle_barrier=SimpleNamespace(labels=["c0"],
                                           values_batch=lambda X, tt: np.ones((len(tt), 1)))))
    xy = np.stack(xy, axis=1)
    traj = {"t": t, "robot_xy": xy, "robot_yaw": np.zeros(xy.shape[:2]),
            "clearance_obstacles": np.ones(xy.shape[:2])}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = plot_mobile(tmp_path / "plot.png", scn, plans, traj)
        _legend_clear_of_axes(fig)
    for ax in fig.axes:
        leg = ax.get_legend()
        assert leg is not None and len(leg.get_texts()) <= 5


def test_many_robot_recording_groups_its_views(tmp_path):
    """64 executed robots: a few views, one per quantity holding every robot, not 64 tabs."""
    from cbfrrt.experiments.artifacts.recording import Recorder

    rec = Recorder(tmp_path / "r.rrd", "many", recording_id="many")
    names = [f"r{i}" for i in range(64)]
    rec.robots, rec.planned, rec.executed, rec.has_mpc = list(names), set(names), set(names), set(names)
    rec.close()
    views, _, _ = _read(tmp_path / "r.rrd")
    assert 3 <= len(views) <= 8
