"""Which implementation runs :meth:`safety_filter.core.DHICBFFilter.filter`.

Both run the one source of the step, :func:`safety_filter.step.filter_step`: ``"python"`` as
written, ``"numba"`` compiled (:func:`safety_filter.compilation.compiled`, the optional extra
``panda-ilc[fast]``), so their results agree bit for bit (``tests/test_filter_fast.py``).
``"auto"`` picks numba when it is installed and its compiled code is ready; while
:mod:`safety_filter.fastpath` compiles it in the background, "auto" runs python and such a
filter takes the compiled step from the first iteration start after it is ready
(:func:`awaits_compiled`, :func:`compiled_state`).

This module does not import numba (importing it costs about half a second): the check is
:func:`numba_available`.
"""

from __future__ import annotations

import importlib
import importlib.util
import warnings
from typing import Literal

from safety_filter import fastpath
from safety_filter.errors import ConfigurationError, SafetyFilterWarning

__all__ = [
    "BACKENDS",
    "FAST_EXTRA",
    "Backend",
    "awaits_compiled",
    "compiled_state",
    "numba_available",
    "resolve_backend",
]

Backend = Literal["auto", "python", "numba"]
BACKENDS: tuple[str, ...] = ("auto", "python", "numba")
FAST_EXTRA = "panda-ilc[fast]"
"""The optional extra that installs numba (``pip install 'panda-ilc[fast]'``)."""


def numba_available() -> bool:
    """Whether numba can be imported (found on the path; not imported here)."""
    return importlib.util.find_spec("numba") is not None


def _load_kernel() -> str | None:
    """Import numba (the compiled steps need nothing else); None when it loads, else the reason
    it does not (numba installed but broken, e.g. built for another numpy)."""
    try:
        importlib.import_module("numba")
    except ImportError as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def resolve_backend(backend: object) -> str:
    """The backend a filter runs on: "python" or "numba".

    Args:
        backend: "auto", "python" or "numba".

    Raises:
        ConfigurationError: unknown backend; "numba" without numba installed (or with a numba
            that fails to import).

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
        reason = _load_kernel()
        if reason is not None:
            raise ConfigurationError(f'backend="numba": numba is installed but fails: {reason}')
        # fastpath hook: a cold cache is compiled here (said once)
        ready = fastpath.gate(explicit=True)
        if not ready.ok:
            raise ConfigurationError(f'backend="numba": compiling failed: {ready.reason}')
        return "numba"
    if not numba_available():
        return "python"
    # fastpath hook: a cold cache is compiled in the background (said once); python meanwhile
    ready = fastpath.gate(explicit=False)
    if not ready.ok and not ready.broken:
        return "python"
    reason = ready.reason if not ready.ok else _load_kernel()
    if reason is not None:
        warnings.warn(
            f'backend="auto" runs the Python reference: numba is installed but fails ({reason})',
            SafetyFilterWarning,
            stacklevel=3,
        )
        return "python"
    return "numba"


def compiled_state() -> Literal["ready", "pending", "never"]:
    """For a filter that ``backend="auto"`` put on python while the steps compile in the
    background: "ready" (its compiled step can run now), "pending" (ask again later) or
    "never" (the compilation failed or was not allowed: stay on python)."""
    ready = fastpath.gate(explicit=False)
    if ready.ok:
        return "ready" if _load_kernel() is None else "never"
    return "never" if ready.lasting else "pending"


def awaits_compiled(backend: object) -> bool:
    """Whether a filter that :func:`resolve_backend` put on python runs compiled once the
    background compilation ends (``backend="auto"``, numba installed, the cache compiling)."""
    return backend == "auto" and numba_available() and compiled_state() == "pending"
