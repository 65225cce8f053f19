"""Model-free safety filters for PandaILC-v0 and for any robot loop (DHI-CBF and comparators)."""

from __future__ import annotations

__all__: list[str] = []
