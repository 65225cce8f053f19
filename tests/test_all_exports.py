"""Every module of the project's packages declares ``__all__`` and every name in it imports.

Modules are discovered with pkgutil, so new modules are covered without editing this file.
"""

from __future__ import annotations

import importlib
import pkgutil

import pytest

PACKAGES = ("panda_ilc_env", "safety_filter", "agents")
OPTIONAL = {
    "torch", "stable_baselines3", "matplotlib", "imageio", "ray", "tensorboard", "numba",
    "llvmlite",
}  # fmt: skip
"""Optional dependencies (extras): a module that needs a missing one is skipped, not failed."""


def _modules() -> list[str]:
    names: list[str] = []
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        names.append(pkg_name)
        for info in pkgutil.walk_packages(pkg.__path__, prefix=f"{pkg_name}."):
            names.append(info.name)
    return sorted(names)


MODULES = _modules()


def test_discovery_finds_the_env_modules() -> None:
    for name in ("panda_ilc_env.env", "panda_ilc_env.task", "panda_ilc_env.memory"):
        assert name in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_every_name_in_all_imports(name: str) -> None:
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] in OPTIONAL:
            pytest.skip(f"{name} needs the optional dependency {exc.name}")
        raise
    exported = getattr(module, "__all__", None)
    assert exported is not None, f"{name} has no __all__"
    assert isinstance(exported, list | tuple)
    assert len(set(exported)) == len(exported), f"{name}.__all__ has duplicates"
    missing = [n for n in exported if not hasattr(module, n)]
    assert not missing, f"{name}.__all__ lists names it does not define: {missing}"
    namespace: dict[str, object] = {}
    exec(f"from {name} import *", namespace)  # the star import a user would write
    assert set(exported) <= set(namespace)
