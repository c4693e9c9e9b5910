"""Old import path of :mod:`experiments.bench.sweep`, kept until nothing imports it."""

from experiments.bench.sweep import load_finished, parse_axes, summarize  # noqa: F401
