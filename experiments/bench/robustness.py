"""Robustness levels: perturbations of the world (or of what the controller sees) that
the planner does not know, for ``cbfrrt sweep SCENARIO --robustness``.

A level is ``KIND-VALUE`` (:data:`KINDS`; the README's robustness table says what each
changes), levels combine with ``+`` (``mass-1.3+noise-0.05``), ``nominal`` is none. A
level becomes a :class:`Perturbation` passed to
:func:`cbfrrt.experiments.mobile.execute.execute_mobile`: it changes the scenario executed, the compiled
scene's physics and the safety filters, nothing else; its randomness comes from the job's
seed.

Arms take the ``speed`` level only (the sphere-speed level): :meth:`Perturbation.scenario`
is then the arm scenario whose spheres the simulation moves at that speed
(:func:`moved_spheres`), while the plan assumed the nominal motion.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from cbfrrt.experiments.arm.schema import SphereSpec
from cbfrrt.experiments.errors import InputError
from cbfrrt.experiments.mobile.schema import ObstacleSpec
from cbfrrt.planning.mobile.barriers import DiscBarrier
from cbfrrt.planning.mobile.obstacles import ConstantVelocityDiscs, DiscUnion

KINDS = {
    "mass": "robot mass and inertia x F",
    "friction": "wheel sliding friction x F",
    "gain": "wheel servo command gain x F",
    "noise": "obstacle-position noise seen by the safety filter, sigma [m]",
    "speed": "obstacle speed [m/s] (the planner assumed the nominal motion)",
}
DEFAULT_LEVEL_NAMES = ["nominal", "mass-0.7", "mass-1.3", "friction-0.7", "friction-1.3",
                       "gain-0.8", "gain-1.2", "noise-0.02", "noise-0.05", "speed-0.25",
                       "speed-0.5"]
DESCRIPTION = ("mass-F, friction-F (wheels), gain-F (wheel servo command gain): factors; "
               "noise-S: sigma [m] of the obstacle centres the safety filter sees; speed-S: "
               "obstacle speed [m/s]")


def parse_level(name: str) -> tuple[str, dict]:
    name = name.strip()
    if name in ("nominal", "none", ""):
        return "nominal", {}
    pert: dict[str, float] = {}
    for part in name.split("+"):
        kind, sep, value = part.strip().partition("-")
        if not sep or kind not in KINDS:
            raise InputError(f"--levels: {part!r} is not KIND-VALUE with KIND one of "
                             f"{', '.join(KINDS)} (or 'nominal')")
        try:
            x = float(value)
        except ValueError:
            raise InputError(f"--levels: {part!r}: {value!r} is not a number") from None
        if kind in pert:
            raise InputError(f"--levels: {name!r} sets {kind} twice")
        pert[kind] = x
    _check_values(pert, name)
    return name, pert


def parse_levels(text: str) -> list[tuple[str, dict]]:
    """``"nominal,mass-1.3"`` -> the levels; one given twice (``mass-1.3`` and ``mass-1.30``,
    ``none`` and ``nominal``) is an error: their rows would pool each other's jobs."""
    out: list[tuple[str, dict]] = []
    for part in (text or "").split(","):
        if part.strip():
            name, pert = parse_level(part)
            for other, seen in out:
                if seen == pert:
                    raise InputError(f"--levels: {part.strip()!r} is the same level as "
                                     f"{other!r}; list each level once")
            out.append((name, pert))
    if not out:
        raise InputError("--levels: no level given")
    return out


def _check_values(pert: dict, name: str) -> None:
    for kind, x in pert.items():
        if not math.isfinite(x):
            raise InputError(f"--levels {name}: {kind} must be finite, got {x}")
        if kind in ("mass", "friction", "gain") and not x > 0:
            raise InputError(f"--levels {name}: {kind} factor must be positive, got {x}")
        if kind in ("noise", "speed") and x < 0:
            raise InputError(f"--levels {name}: {kind} must be non-negative, got {x}")
        if kind == "speed" and x > 100:
            raise InputError(f"--levels {name}: obstacle speed {x} m/s is not plausible")


ARM_KINDS = ("speed",)  # the levels that apply to arms (their spheres' speed)


def check_perturbation(scn, pert: dict | None) -> None:
    """Whether a level applies to the scenario (raises InputError)."""
    if pert:
        name = "+".join(f"{k}-{v}" for k, v in pert.items())
        _check_values(pert, name)
        other = sorted(set(pert) - set(ARM_KINDS))
        if scn.type == "arm" and other:
            raise InputError(f"--levels {name}: {other[0]} perturbs mobile robots; an arm "
                             f"scenario takes {', '.join(ARM_KINDS)} only")


DEFAULT_LEVELS = [parse_level(n) for n in DEFAULT_LEVEL_NAMES]


def default_levels(scn) -> list[tuple[str, dict]]:
    """The default levels that apply to ``scn`` (an arm: ``nominal`` and the speed ones)."""
    if scn.type != "arm":
        return list(DEFAULT_LEVELS)
    return [(n, p) for n, p in DEFAULT_LEVELS if set(p) <= set(ARM_KINDS)]


# --------------------------------------------------------------------------- applying them


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0x524F42, stream)))


def moved_spheres(scn, speed: float, seed: int):
    """The arm scenario with every sphere that moves at constant velocity (or is static)
    moving at ``speed`` [m/s]: a moving one along its own direction, a static one in a
    direction drawn from ``seed`` (uniform on the sphere, in the sphere's frame); a
    sphere with a sinusoid or random-walk motion keeps it."""
    rng = _rng(seed, 1)
    obstacles = []
    for o in scn.obstacles:
        g = rng.standard_normal(3)  # drawn for every sphere: stable streams
        if o.motion is not None and o.motion.kind != "constant":
            obstacles.append(o)
            continue
        v = np.array(o.velocity, float)
        norm = float(np.linalg.norm(v))
        d = v / norm if norm > 0 else g / max(float(np.linalg.norm(g)), 1e-300)
        obstacles.append(SphereSpec.model_validate(
            {**o.model_dump(exclude_unset=True), "velocity": [float(speed * x) for x in d]}))
    return scn.model_copy(update={"obstacles": obstacles})


def moved_obstacles(scn, speed: float, seed: int):
    """The scenario with every obstacle moving at ``speed``: a moving one along its own
    direction, a static one in a direction drawn from ``seed`` (arms:
    :func:`moved_spheres`)."""
    if scn.type == "arm":
        return moved_spheres(scn, speed, seed)
    rng = _rng(seed, 1)
    obstacles = []
    for o in scn.obstacles:
        v = np.array(o.velocity, float)
        angle = rng.uniform(-math.pi, math.pi)  # drawn for every obstacle: stable streams
        norm = float(np.hypot(*v))
        d = v / norm if norm > 0 else np.array([math.cos(angle), math.sin(angle)])
        obstacles.append(ObstacleSpec(center=list(o.center), radius=o.radius,
                                      velocity=[float(speed * d[0]), float(speed * d[1])]))
    return scn.model_copy(update={"obstacles": obstacles})


def perturb_model(scene, pert: dict) -> None:
    """Scale masses and inertias, the wheels' sliding friction (their geoms win the floor
    contact by priority) and the wheel servos' command gain (``biasprm`` keeps ``-kv``, so
    a wheel settles at the factor times the commanded speed) of every robot in a
    compiled scene."""
    m = scene.model
    for i in range(scene.n_robots):
        frame = m.body(f"robot{i}/").id
        bodies = np.flatnonzero(m.body_rootid == frame)
        if "mass" in pert:
            m.body_mass[bodies] *= pert["mass"]
            m.body_inertia[bodies] *= pert["mass"]
        if "friction" in pert:
            for side in ("left", "right"):
                m.geom_friction[m.geom(f"robot{i}/{side}_wheel").id, 0] *= pert["friction"]
        if "gain" in pert:
            for side in ("left", "right"):
                m.actuator_gainprm[m.actuator(f"robot{i}/{side}_wheel").id, 0] *= pert["gain"]
    mujoco.mj_setConst(m, scene.data)
    scene.reset()


class NoisyFilter:
    """A safety filter whose obstacle circles are seen with Gaussian position noise, drawn
    anew at every call (the MPC, if any, and the clearance checks see the true ones).

    A :class:`~cbfrrt.planning.cbf.safety_filter.CBFFilter` over a chassis filter ``inner``:
    it perturbs the circles of the barrier it is given (``inner``'s own by default), then
    calls ``inner`` with them.  ``inner`` is never modified."""

    def __init__(self, inner, sigma: float, rng: np.random.Generator):
        self.inner = inner
        self.sigma = float(sigma)
        self.rng = rng
        self.nominal = inner.barrier.discs  # the circles (make_controllers builds them)

    @property
    def barrier(self):
        """The inner filter's default barrier (the true circles)."""
        return self.inner.barrier

    @property
    def last(self):
        return self.inner.last

    @property
    def recovered(self) -> int:
        return getattr(self.inner, "recovered", 0)

    @property
    def v_max(self) -> float:
        return self.inner.v_max

    @property
    def omega_max(self) -> float:
        return self.inner.omega_max

    def perturbed(self, b):
        nom = self.nominal
        if not len(nom.radii):
            return b
        seen = ConstantVelocityDiscs(nom.centers + self.rng.normal(0.0, self.sigma,
                                                                   nom.centers.shape),
                                     nom.velocities, nom.radii)
        if b.discs is nom:
            return DiscBarrier(seen, b.k)
        if isinstance(b.discs, DiscUnion) and b.discs.parts and b.discs.parts[0] is nom:
            return DiscBarrier(DiscUnion([seen, *b.discs.parts[1:]]), b.k)
        return b

    def filter(self, t, pose, v, omega, barrier=None):
        """The inner filter's ``(v, omega, status)`` among the noisy circles of ``barrier``
        (default: the inner filter's)."""
        b = self.inner.barrier if barrier is None else barrier
        return self.inner.filter(t, pose, v, omega, self.perturbed(b))

    def apply(self, t, state, u_ref, barrier):
        """:class:`~cbfrrt.planning.cbf.safety_filter.CBFFilter`: the inner filter's answer
        among the noisy circles of ``barrier``."""
        return self.inner.apply(t, state, u_ref, self.perturbed(barrier))


class Perturbation:
    """One robustness level for one job (its randomness drawn from the job's ``seed``)."""

    def __init__(self, pert: dict, seed: int):
        self.pert, self.seed = dict(pert), int(seed)
        self.physical = {k: v for k, v in pert.items() if k in ("mass", "friction", "gain")}
        self.sigma = float(pert.get("noise", 0.0))

    def scenario(self, scn):
        """The scenario executed (the obstacles' true motion)."""
        return moved_obstacles(scn, self.pert["speed"], self.seed) if "speed" in self.pert else scn

    def scene(self, scene) -> None:
        """Perturb the compiled scene's physics in place."""
        if self.physical:
            perturb_model(scene, self.physical)

    def controllers(self, ctrls: list) -> list:
        """The ``(tracker, filter)`` pairs, each filter seeing noisy obstacle positions."""
        if self.sigma <= 0:
            return ctrls
        rng = _rng(self.seed, 2)
        return [(tracker, NoisyFilter(filt, self.sigma, rng)) for tracker, filt in ctrls]

