"""Shared helpers of the arm tests."""

from __future__ import annotations

from cbfrrt.planning.geometry import Sphere


def spheres_near(arm, rng, n=4):
    """Spheres scattered around the arm's links at a random configuration (some close,
    some far)."""
    kin = arm.kinematics()
    q = rng.uniform(arm.lower, arm.upper)
    p0, p1 = kin.segments(q)
    scale = 0.5 * max(c.length for c in arm.capsules)
    out = []
    for _ in range(n):
        j = rng.integers(len(p0))
        base = p0[j] + rng.uniform(-0.5, 1.5) * (p1[j] - p0[j])
        out.append(Sphere(base + rng.normal(size=3) * scale, rng.uniform(0.05, 0.3) * scale))
    return out
