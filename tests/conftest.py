"""Test-session setup: the tests are an entry point, so they choose MuJoCo's OpenGL backend
before anything imports ``mujoco`` (the package's modules set no environment variable)."""

from cbfrrt.sim.gl import ensure_gl

ensure_gl()
