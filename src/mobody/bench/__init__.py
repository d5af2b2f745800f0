"""Benchmarks: update-loop throughput (`speed`); the grid runner and report come later."""
