"""The mobile closed loop's MuJoCo side: :class:`MobileLoop` reads the measured state
(the monitor's poses, the scene's velocities and time), asks the computing controller
(:class:`cbfrrt.control.mobile.controllers.MobileControl`) for the commands, sends them and
steps the physics; :class:`MobileFrames` captures a video frame after every period; and
:func:`run_mobile` runs them with :func:`cbfrrt.sim.loop.run`. No file I/O, no logging.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from cbfrrt.control.mobile import bookkeeping as _bk
from cbfrrt.control.mobile import mpc_kernel as _mk
from cbfrrt.control.mobile.filter_kernel import warm_up
from cbfrrt.sim import loop
from cbfrrt.sim.mobile import clearance_kernel as _ck
from cbfrrt.sim.mobile import state_kernel as _sk

# Visual geoms of the robot that the chassis covers from above (assets/diffdrive): the top
# camera never sees them, and each costs ~90 us a frame with the software rasteriser.
UNDER_CHASSIS = ("wheel_visual", "caster_front_visual", "caster_back_visual")


def hide_under_chassis(model) -> list[int]:
    """Make those geoms transparent (MuJoCo skips alpha-0 geoms); returns their ids."""
    ids = [i for i in range(model.ngeom)
           if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "").endswith(UNDER_CHASSIS)]
    model.geom_rgba[ids, 3] = 0.0
    return ids


class MobileLoop:
    """The :class:`cbfrrt.sim.loop.Controller` of a mobile run: MuJoCo in, ``control``'s
    commands out, ``n_phys`` physics steps per control period."""

    def __init__(self, scene, monitor, control, n_phys: int):
        self.scene, self.monitor, self.control, self.n_phys = scene, monitor, control, n_phys
        self._vel = np.empty((scene.n_robots, 2))  # the measured speeds, read each period

    @property
    def n_steps(self) -> int:
        """The controller's (a replan can grow it while running)."""
        return self.control.n_steps

    def advance(self) -> str | None:
        """One control period of physics; why it became unstable, or ``None``."""
        self.scene.step(self.n_phys)
        return self.scene.check_unstable(after_step=True)

    def command(self, k: int) -> None:
        """Period ``k``'s commands from the measured poses (and, for the CBF-MPC, speeds),
        sent to every robot in one call (:meth:`MobileScene.set_unicycle_commands`)."""
        scene = self.scene
        vel = scene.robot_velocities(self._vel) if self.control.mpc is not None else None
        self.control.command(k, scene.data.time, self.monitor.pose, vel,
                             scene.set_unicycle_commands)

    def after_step(self, k: int) -> bool:
        return self.control.after_step(k, self.scene.data.time, self.monitor.pose)


class MobileFrames:
    """A video frame after every period (a :mod:`cbfrrt.sim.loop` observer): the scene as
    simulated, with ``draw(k, poses, xy_so_far)``'s overlays (the trails so far are kept
    here, ``(k + 1, R, 2)``)."""

    def __init__(self, video, scene, monitor, n_rows: int, draw):
        self.video, self.scene, self.monitor, self.draw = video, scene, monitor, draw
        self.xy = np.zeros((n_rows, scene.n_robots, 2))

    def __call__(self, k: int) -> None:
        poses = self.monitor.pose
        if k >= len(self.xy):
            self.xy = np.concatenate([self.xy, np.zeros((k + 1 - len(self.xy), *self.xy.shape[1:]))])
        self.xy[k] = poses[:, :2]
        if k == 0:
            return
        self.video.capture(self.scene.render_data(),
                           self.draw(k, [tuple(p) for p in poses.tolist()], self.xy[: k + 1]))


def run_mobile(scene, monitor, control, n_phys: int, observers=()) -> loop.LoopResult:
    """Run ``control`` in closed loop on ``scene`` (``monitor`` logging every period), the
    compiled kernels loaded first so that JIT compilation stays out of the timed loop."""
    warm_up()
    _mk.warm_up()
    _ck.warm_up()
    _sk.warm_up()
    _bk.warm_up()
    ml = MobileLoop(scene, monitor, control, n_phys)
    return loop.run(ml.advance, ml, [monitor], list(observers))


def physics_alone(scene, commands, n_phys: int) -> float:
    """Wall seconds [s] the physics alone takes to replay ``commands`` (``(n, R, 2)``, one
    ``(v, omega)`` per robot and control period, e.g. a closed-loop run's trajectory
    ``"command"``) on ``scene`` from its reset state: the loop's physics steps, its
    command writes (the same batched call, :meth:`MobileScene.set_unicycle_commands`) and
    stability check, without controller, monitors or observers.  A closed loop's
    ``wall_time_s`` over the same periods gives the loop/physics ratio (this / that: 1 is
    a loop that costs nothing beyond its physics)."""
    scene.reset()
    rows = np.ascontiguousarray(np.asarray(commands, float).transpose(0, 2, 1))  # (n, 2, R)
    send = scene.set_unicycle_commands
    t0 = time.perf_counter()
    for v, w in rows:
        send(v, w)
        scene.step(n_phys)
        if scene.check_unstable(after_step=True):
            break
    return time.perf_counter() - t0


def replay_poses(scene, commands, n_phys: int) -> np.ndarray:
    """The poses ``(n + 1, R, 3)`` of ``scene`` from its reset state under ``commands``
    (``(n, R, 2)``, ``(v, omega)`` per robot and control period), open loop: e.g. the
    light and the wheeled robot model on the same commands."""
    scene.reset()
    out = [scene.robot_poses()]
    for row in np.asarray(commands, float):
        scene.set_unicycle_commands(row[:, 0], row[:, 1])
        scene.step(n_phys)
        out.append(scene.robot_poses())
    return np.array(out, float)
