"""Benchmarks of fg_refine (run as ``python -m benchmarks``); figures go to docs/benchmarks.md."""
