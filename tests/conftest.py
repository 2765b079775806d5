"""The suite's JAX compilation cache: one fresh folder per test session, shared by the xdist workers.

Importing jdem turns on JAX's persistent compilation cache in the user's cache folder (jdem/__init__.py).
The tests use a folder of their own instead, so that they neither depend on nor fill the user's cache:
the controller makes it before the workers start (they inherit the environment) and removes it at the
end. Many tests compile the same programs (every `jdem` subprocess, every factory rebuilt per test), and
loading them from the cache is bitwise the same program. A `JAX_COMPILATION_CACHE_DIR` set by the caller
is used as it is.
"""

import os
import shutil
import tempfile

import pytest

SESSION_CACHE = "JDEM_TEST_SESSION_COMPILATION_CACHE"  # set by the controller for the folder it removes

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ[SESSION_CACHE] = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jdem-tests-xla-")


def pytest_unconfigure(config: pytest.Config) -> None:
    """The controller (or a run without workers) removes the folder it made."""
    if not hasattr(config, "workerinput") and SESSION_CACHE in os.environ:
        shutil.rmtree(os.environ.pop(SESSION_CACHE), ignore_errors=True)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """A module whose tests share a module-scoped fixture runs on one xdist worker (its own xdist group).

    Under `--dist loadgroup` the tests of no group go to whichever worker is free, so each worker that ran one
    of a module's tests built that module's fixture again (a filled bed or ring cell: 10–20 s each). A test
    that names its own group keeps it.
    """
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        definitions = getattr(item, "_fixtureinfo", None)
        if definitions is not None and any(
            definition.scope == "module" for chain in definitions.name2fixturedefs.values() for definition in chain
        ):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
