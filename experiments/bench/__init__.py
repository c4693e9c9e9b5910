"""Benchmarks, sweeps and campaigns: ``cbfrrt bench <subcommand>``, ``cbfrrt sweep``,
``cbfrrt campaign`` (:mod:`cbfrrt.experiments.bench.cli` builds their parsers)."""
