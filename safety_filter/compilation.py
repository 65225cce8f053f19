"""One source for each control step, run by both backends.

A control step (the filter's, the env's, an agent's law) is written once as a plain Python
function over numpy arrays and named tuples, in the subset of Python that numba compiles, and
marked :func:`kernel`. The Python backend calls that function itself; the compiled backend
calls :func:`compiled` of it: numba's compilation of the *same code object*, whose calls to
other kernels are bound to their compiled versions. Parity between the backends therefore holds
by construction (numba without fast-math does the same IEEE operations in the same order), and
the tests check it bit for bit.

This module does not import numba until :func:`compiled` is called.

Caching: numba caches each compiled function on disk next to its source (or under
``NUMBA_CACHE_DIR``), keyed by that function's own file and bytecode only, so a change to a
kernel it calls in *another* file would leave a stale cache. :func:`compiled` therefore puts the
cache of each function in a folder named by a fingerprint of the source of every kernel it
reaches (their code objects as loaded), so an edit anywhere in a step's call tree compiles it
afresh, and a process that still runs older code never shares a cache with newer code.

Variants: ``compiled(f, bind={"name": g})`` compiles the same code object of ``f`` with its
callee ``name`` bound to kernel ``g`` instead (for instance the fused loop with another filter's
step): one more function, built and cached apart from ``compiled(f)`` (its own key in this
process, its own fingerprint on disk).
"""

from __future__ import annotations

import hashlib
import marshal
import os
import sys
import types
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from safety_filter.cache import cache_root

__all__ = ["compiled", "is_kernel", "kernel", "kernel_sources"]

F = TypeVar("F", bound=Callable[..., Any])

_KERNELS: dict[tuple[str, str], types.FunctionType] = {}
_COMPILED: dict[tuple[Any, ...], Any] = {}


def _key(f: types.FunctionType) -> tuple[str, str]:
    return f.__module__, f.__qualname__


def kernel(f: F) -> F:
    """Mark ``f`` as a control-step function that both backends run (returns ``f`` itself).

    ``f`` must be a module-level function in numba's nopython subset; the kernels it calls are
    found by name in its module's globals."""
    if not isinstance(f, types.FunctionType):
        raise TypeError(f"kernel() needs a plain function, got {f!r}")
    _KERNELS[_key(f)] = f
    return f


_PROJECT = ("safety_filter", "panda_ilc_env", "agents")
"""Packages whose plain functions a compiled step may call (they are compiled with it)."""


def is_kernel(f: object) -> bool:
    """Whether ``f`` can be compiled as a step: marked with :func:`kernel`, or a plain
    module-level function of this project's packages (the env's and the agents' steps, which do
    not import this module)."""
    if not isinstance(f, types.FunctionType) or f.__name__ == "<lambda>":
        return False
    return _KERNELS.get(_key(f)) is f or f.__module__.split(".")[0] in _PROJECT


def _callees(
    f: types.FunctionType, bind: Mapping[str, types.FunctionType] | None = None
) -> dict[str, types.FunctionType]:
    """The steps ``f`` calls by a global name (the names its code reads), ``bind`` replacing
    some of them."""
    out: dict[str, types.FunctionType] = {}
    for name in f.__code__.co_names:
        g = f.__globals__.get(name)
        if g is not f and isinstance(g, types.FunctionType) and is_kernel(g):
            out[name] = g
    if bind:
        out.update(bind)
    return out


def kernel_sources(
    f: types.FunctionType, bind: Mapping[str, types.FunctionType] | None = None
) -> list[types.FunctionType]:
    """``f`` and every kernel it reaches (with ``f``'s callees replaced by ``bind``), in a
    stable order."""
    seen: dict[tuple[str, str], types.FunctionType] = {_key(f): f}
    todo = list(_callees(f, bind).values())
    while todo:
        g = todo.pop()
        if _key(g) in seen:
            continue
        seen[_key(g)] = g
        todo.extend(_callees(g).values())
    return [seen[k] for k in sorted(seen)]


def _check_bind(f: types.FunctionType, bind: Mapping[str, Any]) -> dict[str, types.FunctionType]:
    """``bind`` checked: each name a kernel ``f`` calls, each value a kernel."""
    own = _callees(f)
    for name, g in bind.items():
        if name not in own:
            raise TypeError(
                f"{f.__qualname__} calls no kernel {name!r}; it calls: {', '.join(sorted(own))}"
            )
        if not isinstance(g, types.FunctionType) or not is_kernel(g):
            raise TypeError(f"bind[{name!r}] = {g!r} is not a step function (a kernel)")
    return dict(bind)


def _fingerprint(
    f: types.FunctionType, bind: Mapping[str, types.FunctionType] | None = None
) -> str:
    """A hash of the code of ``f``'s call tree (the code objects in memory, not the files on
    disk, which may have been edited since they were imported), numba's and Python's versions;
    a variant's bindings go in too."""
    import numba

    h = hashlib.sha256(f"{numba.__version__} {sys.version}".encode())
    for name, g in sorted((bind or {}).items()):
        h.update(f"bind {name}={g.__module__}.{g.__qualname__}\n".encode())
    for g in kernel_sources(f, bind):
        h.update(f"{g.__module__}.{g.__qualname__}\n".encode())
        # version 2: no back-references, whose use depends on reference counts (a key that
        # changed with what the process ran before, so another process missed the cache)
        h.update(marshal.dumps(g.__code__, 2))
        h.update(repr(g.__defaults__).encode())
        # numba freezes the global constants a function reads (index tuples, flags) into its
        # code, and the named tuples it builds are types of its signature: both go in
        for name in g.__code__.co_names:
            v = g.__globals__.get(name)
            if isinstance(v, int | float | bool | str | tuple):
                h.update(f"{name}={v!r}".encode())
            elif isinstance(v, type) and hasattr(v, "_fields"):
                h.update(f"{name}{v._fields!r}".encode())
    return h.hexdigest()[:16]


def compiled(f: F, bind: Mapping[str, Callable[..., Any]] | None = None) -> F:
    """numba's compilation of kernel ``f`` (nopython, ``nogil``, cached on disk), with the
    kernels it calls bound to their own compiled versions; built once per process.

    Args:
        f: the kernel.
        bind: callee name -> kernel: a variant of ``f`` whose call of that name runs the other
            kernel (compiled), keyed and cached apart from ``compiled(f)``.

    Raises:
        ImportError: numba is not installed.
        TypeError: ``f`` is not a :func:`kernel`; a name of ``bind`` is not a kernel ``f``
            calls, or its value is not a kernel.
    """
    if not isinstance(f, types.FunctionType) or not is_kernel(f):
        raise TypeError(f"{f!r} is not a step function (a kernel)")
    fn = f
    binding = _check_bind(fn, bind) if bind else {}
    key: tuple[Any, ...] = _key(fn) + tuple(sorted((name, *_key(g)) for name, g in binding.items()))
    done = _COMPILED.get(key)
    if done is not None:
        return done
    import numba

    config: Any = numba.config  # CACHE_DIR is set from the environment at import
    namespace = dict(fn.__globals__)
    for name, callee in _callees(fn, binding).items():
        namespace[name] = compiled(callee)
    clone = types.FunctionType(fn.__code__, namespace, fn.__name__, fn.__defaults__)
    clone.__qualname__, clone.__module__ = fn.__qualname__, fn.__module__
    clone.__doc__ = fn.__doc__
    base = cache_root()
    saved = config.CACHE_DIR
    try:
        if base is not None:
            # one folder per call-tree fingerprint: a stale tree is never loaded
            config.CACHE_DIR = os.path.join(base, _fingerprint(fn, binding))
            dispatcher = numba.njit(cache=True, nogil=True)(clone)
        else:  # nowhere to write a cache: compile in memory only
            dispatcher = numba.njit(cache=False, nogil=True)(clone)
    finally:
        config.CACHE_DIR = saved
    _COMPILED[key] = dispatcher
    result: Any = dispatcher
    return result
