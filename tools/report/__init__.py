"""Generators of docs/results.md and docs/benchmarks.md from results/."""
