"""Benchmarks, training and figure reproduction for panda-ilc."""
