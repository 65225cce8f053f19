"""Which implementation runs :meth:`safety_filter.core.DHICBFFilter.filter`.

``"python"`` is the reference: the control step on Python floats in
:mod:`safety_filter.core` and :mod:`safety_filter.model`. ``"numba"`` runs the same step as one
compiled call over flat float64 arrays (:mod:`safety_filter.kernel`, the optional extra
``panda-ilc[fast]``); its results are tested against the reference
(``tests/test_filter_fast.py``). ``"auto"`` picks numba when it is installed and the filter
builds its own :class:`~safety_filter.model.DataDrivenModel` (``model=None``), else python.

This module does not import numba (importing it costs about half a second): the check is
:func:`numba_available`.
"""

from __future__ import annotations

import importlib.util
from typing import Literal

from safety_filter.errors import ConfigurationError

__all__ = ["BACKENDS", "FAST_EXTRA", "Backend", "numba_available", "resolve_backend"]

Backend = Literal["auto", "python", "numba"]
BACKENDS: tuple[str, ...] = ("auto", "python", "numba")
FAST_EXTRA = "panda-ilc[fast]"
"""The optional extra that installs numba (``pip install 'panda-ilc[fast]'``)."""


def numba_available() -> bool:
    """Whether numba can be imported (found on the path; not imported here)."""
    return importlib.util.find_spec("numba") is not None


def resolve_backend(backend: object, default_model: bool) -> str:
    """The backend a filter runs on: "python" or "numba".

    Args:
        backend: "auto", "python" or "numba".
        default_model: whether the filter builds its own DataDrivenModel (the only model the
            kernel implements).

    Raises:
        ConfigurationError: unknown backend; "numba" without numba installed, or with a model
            the kernel does not implement.
    """
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ConfigurationError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if backend == "python":
        return "python"
    if backend == "numba":
        if not numba_available():
            raise ConfigurationError(
                f'backend="numba" needs numba: install the optional extra {FAST_EXTRA} '
                '(pip install \'panda-ilc[fast]\'), or use backend="python" / "auto"'
            )
        if not default_model:
            raise ConfigurationError(
                'backend="numba" implements the default DataDrivenModel only (model=None); '
                'a custom model runs on backend="python"'
            )
        return "numba"
    return "numba" if default_model and numba_available() else "python"
