"""Benchmark scripts; run them as modules from the repository root, for example
`python -m benchmarks.sim` (a script named sim.py beside the `sim` package would
otherwise shadow it)."""
