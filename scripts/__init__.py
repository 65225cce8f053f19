"""Benchmarks, training and figure reproduction for panda-ilc."""

__all__: list[str] = []
