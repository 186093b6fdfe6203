"""Benchmarks (`ffc-twin bench NAME`): each module prints figures, never asserts timings."""
