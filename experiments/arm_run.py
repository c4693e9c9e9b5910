"""Old home of the arm run (now :mod:`experiments.families.arm`), until the lead removes it."""

from experiments.families.arm import execute, plan_summary, reference_to_goal, time_scale  # noqa: F401
