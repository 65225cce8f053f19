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

import importlib
import importlib.util
import warnings
from typing import Literal

from safety_filter.errors import ConfigurationError, SafetyFilterWarning

__all__ = ["BACKENDS", "FAST_EXTRA", "Backend", "numba_available", "resolve_backend"]

Backend = Literal["auto", "python", "numba"]
BACKENDS: tuple[str, ...] = ("auto", "python", "numba")
FAST_EXTRA = "panda-ilc[fast]"
"""The optional extra that installs numba (``pip install 'panda-ilc[fast]'``)."""


def numba_available() -> bool:
    """Whether numba can be imported (found on the path; not imported here)."""
    return importlib.util.find_spec("numba") is not None


def _load_kernel() -> str | None:
    """Import the kernel module (and numba); None when it loads, else the reason it does not
    (numba installed but broken, e.g. built for another numpy)."""
    try:
        importlib.import_module("safety_filter.kernel")
    except ImportError as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def resolve_backend(backend: object, default_model: bool, python_only: str | None = None) -> str:
    """The backend a filter runs on: "python" or "numba".

    Args:
        backend: "auto", "python" or "numba".
        default_model: whether the filter builds its own DataDrivenModel (the only model the
            kernel implements).
        python_only: why the filter's options need the Python reference (options the kernel
            does not implement, e.g. ``order=1``), or None; "auto" then picks python.

    Raises:
        ConfigurationError: unknown backend; "numba" without numba installed (or with a numba
            that fails to import), with a model or with options the kernel does not implement.

    "auto" with a numba that is installed but fails to import runs python and says why
    (:class:`~safety_filter.errors.SafetyFilterWarning`).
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
        if python_only is not None:
            raise ConfigurationError(
                f'backend="numba" implements the default barrier only: {python_only} runs on '
                'backend="python" (or "auto", which picks it)'
            )
        reason = _load_kernel()
        if reason is not None:
            raise ConfigurationError(f'backend="numba": numba is installed but fails: {reason}')
        return "numba"
    if not (default_model and numba_available()) or python_only is not None:
        return "python"
    reason = _load_kernel()
    if reason is not None:
        warnings.warn(
            f'backend="auto" runs the Python reference: numba is installed but fails ({reason})',
            SafetyFilterWarning,
            stacklevel=3,
        )
        return "python"
    return "numba"
