"""The light robot model for swarms (``robot.model = "light"``): a chassis cylinder on
planar joints, slide ``x``, slide ``y`` and hinge ``yaw`` on the attachment frame, driven
by three velocity servos from the unicycle command; no wheels, casters or floor contact.

It is still a MuJoCo body: its chassis geom (the same cylinder, radius, height and
contact bits as the wheeled robot's) collides with the obstacle cylinders and the other
robots.  The command ``(v, omega)`` is first saturated exactly as the wheeled robot's
wheels would (``wheel_speeds``, one scale factor that keeps the curvature), so both
models admit the same commands; the servos then target the world velocity
``v e(yaw)`` (yaw at the command) and the yaw rate ``omega``, with the time constant
``TAU_S`` and force limits equal to the wheeled drive's peak force and torque.  How far
its motion departs from the wheeled model's on the same commands: ``docs/performance.md``,
"Light robot model".  Pure MJCF construction; :class:`cbfrrt.sim.mobile.scene.MobileScene`
reads and drives it.
"""

from __future__ import annotations

from dm_control import mjcf

TAU_S = 0.02  # [s] velocity-servo time constant (mass / kv), ~ the wheeled drive's
MASS_REF = 1.3  # [kg] the reference wheeled robot's chassis and wheels (radius 0.1 m)
IZ_REF = 0.0068  # [kg m^2] its yaw inertia (chassis and wheels)
HALF_HEIGHT_REF, Z_REF = 0.045, 0.06  # [m] chassis cylinder, as the wheeled robot's


def light_mjcf(spec, index: int, ref) -> mjcf.RootElement:
    """Robot ``index`` of :class:`cbfrrt.sim.mobile.scene.DiffDriveSpec` ``spec`` as the
    light model; ``ref`` the wheeled reference robot (its drive limits)."""
    s = spec.radius / ref.radius
    m, iz = MASS_REF * s ** 3, IZ_REF * s ** 5
    # peak force and torque of the two wheel motors (forcerange torque / wheel radius)
    force = 2.0 * ref.max_torque * s ** 3 * (spec.wheel_radius / ref.wheel_radius) / spec.wheel_radius
    torque = force * spec.track / 2.0
    root = mjcf.RootElement(model=f"robot{index}")
    body = root.worldbody.add("body", name="base")
    body.add("inertial", pos=[0, 0, Z_REF * s], mass=m, diaginertia=[iz / 2, iz / 2, iz])
    for name, kind, axis in (("x", "slide", [1, 0, 0]), ("y", "slide", [0, 1, 0]),
                             ("yaw", "hinge", [0, 0, 1])):
        body.add("joint", name=name, type=kind, axis=axis, damping=0.0, armature=0.0)
    body.add("geom", name="chassis", type="cylinder", size=[spec.radius, HALF_HEIGHT_REF * s],
             pos=[0, 0, Z_REF * s], contype=2, conaffinity=2, condim=3, group=3, density=0,
             friction=[1, 0.005, 0.0001])
    body.add("geom", name="chassis_visual", type="cylinder",
             size=[spec.radius, HALF_HEIGHT_REF * s], pos=[0, 0, Z_REF * s], contype=0,
             conaffinity=0, group=2, density=0, rgba=list(spec.rgba))
    body.add("geom", name="heading_visual", type="box", size=[0.35 * spec.radius, 0.012 * s, 0.002],
             pos=[0.55 * spec.radius, 0, (Z_REF + HALF_HEIGHT_REF) * s + 0.002], contype=0,
             conaffinity=0, group=2, density=0, rgba=[0.95, 0.95, 0.95, 1])
    v_max = spec.max_speed
    w_max = spec.max_omega
    for name, kv, lim, fl in (("x", m / TAU_S, v_max, force), ("y", m / TAU_S, v_max, force),
                              ("yaw", iz / TAU_S, w_max, torque)):
        root.actuator.add("velocity", name=name, joint=name, kv=kv, ctrlrange=[-lim, lim],
                          forcerange=[-fl, fl])
    return root
