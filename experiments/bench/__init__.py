"""Benchmarks, sweeps and campaigns: ``cbfrrt bench <subcommand>``, ``cbfrrt sweep``,
``cbfrrt campaign`` (:mod:`experiments.bench.cli` builds their parsers)."""
