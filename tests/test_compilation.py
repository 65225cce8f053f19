"""safety_filter.compilation: the compiled step is the Python step's own code, and its disk cache
cannot serve code that is not the code in memory."""

from __future__ import annotations

import types

import pytest

from safety_filter import compilation


def _module_function(source: str, name: str, **globals_: object) -> types.FunctionType:
    namespace: dict[str, object] = {"__name__": "safety_filter._probe", **globals_}
    exec(compile(source, "<probe>", "exec"), namespace)
    f = namespace[name]
    assert isinstance(f, types.FunctionType)
    return f


SOURCE = """
def inner(x):
    return x + OFFSET[1]

def outer(x):
    return inner(x) * 2.0
"""


def test_the_fingerprint_follows_code_and_the_constants_it_freezes() -> None:
    pytest.importorskip("numba", reason="the fingerprint names numba's version")
    a = _module_function(SOURCE, "outer", OFFSET=(0, 1))
    b = _module_function(SOURCE, "outer", OFFSET=(0, 1))
    c = _module_function(SOURCE, "outer", OFFSET=(0, 2))  # same code, another constant
    d = _module_function(SOURCE.replace("* 2.0", "* 3.0"), "outer", OFFSET=(0, 1))
    fa, fb, fc, fd = (compilation._fingerprint(f) for f in (a, b, c, d))
    assert fa == fb
    assert fc != fa  # a callee's frozen global changed
    assert fd != fa  # the caller's code changed


def test_a_callee_is_part_of_the_call_tree() -> None:
    f = _module_function(SOURCE, "outer", OFFSET=(0, 1))
    names = [g.__name__ for g in compilation.kernel_sources(f)]
    assert sorted(names) == ["inner", "outer"]


def test_only_step_functions_compile() -> None:
    with pytest.raises(TypeError, match="not a step function"):
        compilation.compiled(len)  # type: ignore[arg-type]


VARIANT_SOURCE = """
def inner(x):
    return x + 1.0

def other(x):
    return x - 1.0

def outer(x):
    return inner(x) * 2.0
"""


def test_a_variant_binds_a_callee_to_another_kernel_and_is_kept_apart(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    pytest.importorskip("numba", reason="the variant is compiled")
    monkeypatch.setattr(compilation, "cache_root", lambda: None)  # exec'd code has no file
    ns: dict[str, object] = {"__name__": "safety_filter._probe_variant"}
    exec(compile(VARIANT_SOURCE, "<probe>", "exec"), ns)
    outer, other = ns["outer"], ns["other"]
    assert isinstance(outer, types.FunctionType) and isinstance(other, types.FunctionType)
    plain = compilation.compiled(outer)
    variant = compilation.compiled(outer, bind={"inner": other})
    assert variant is not plain
    assert variant is compilation.compiled(outer, bind={"inner": other})  # built once
    assert variant.py_func.__code__ is outer.__code__  # the same code, another callee
    assert plain(1.0) == 4.0 and variant(1.0) == 0.0
    assert compilation._fingerprint(outer) != compilation._fingerprint(outer, {"inner": other})
    names = [g.__name__ for g in compilation.kernel_sources(outer, {"inner": other})]
    assert sorted(names) == ["other", "outer"]
    with pytest.raises(TypeError, match="calls no kernel 'nope'; it calls: inner"):
        compilation.compiled(outer, bind={"nope": other})
    with pytest.raises(TypeError, match="is not a step function"):
        compilation.compiled(outer, bind={"inner": len})
