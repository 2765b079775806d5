"""The persistent compilation cache that importing jdem turns on (jdem/__init__.py).

Each check runs in a fresh interpreter: JAX reads the cache options once, and the test run's own
cache (tests/conftest.py) must not leak into what is checked.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

CACHE_VARIABLES = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "JAX_COMPILATION_CACHE_MAX_SIZE")
PRINT_OPTIONS = (
    "import jax; c = jax.config; "
    "print(c.jax_compilation_cache_dir, c.jax_persistent_cache_min_compile_time_secs, c.jax_compilation_cache_max_size)"
)


def environment_without_cache_options(cache_home: Path, **extra: str) -> dict[str, str]:
    environment = {key: value for key, value in os.environ.items() if key not in CACHE_VARIABLES}
    return environment | {"XDG_CACHE_HOME": str(cache_home)} | extra


@pytest.mark.parametrize("imports", ["import jdem", "import jax; import jdem"], ids=["jdem first", "jax first"])
def test_the_default_cache_is_in_the_users_cache_folder_with_its_limits(tmp_path: Path, imports: str) -> None:
    command = [sys.executable, "-c", f"{imports}; {PRINT_OPTIONS}"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, env=environment_without_cache_options(tmp_path))
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [str(tmp_path / "jdem" / "xla"), "0.1", str(2 * 1024**3)]


def test_the_callers_cache_options_are_kept(tmp_path: Path) -> None:
    chosen = {"JAX_COMPILATION_CACHE_DIR": str(tmp_path / "mine"), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "2.5",
              "JAX_COMPILATION_CACHE_MAX_SIZE": "1000000"}
    command = [sys.executable, "-c", f"import jdem; {PRINT_OPTIONS}"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120,
                            env=environment_without_cache_options(tmp_path, **chosen))
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [str(tmp_path / "mine"), "2.5", "1000000"]


def test_a_collision_loaded_from_the_cache_is_bitwise_the_compiled_one(tmp_path: Path) -> None:
    """`jdem collide` twice on an empty cache: the first compiles and stores, the second loads; same CSV bytes."""
    environment = environment_without_cache_options(tmp_path / "home", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    cache = tmp_path / "home" / "jdem" / "xla"
    outputs = []
    for attempt in ("compiled", "loaded"):
        out = tmp_path / f"{attempt}.csv"
        command = [sys.executable, "-m", "jdem", "collide", "--v-rel", "0.4", "--kc-over-k2", "0.2", "--out", str(out)]
        result = subprocess.run(command, capture_output=True, text=True, timeout=120, env=environment)
        assert result.returncode == 0, result.stderr
        if attempt == "compiled":
            stored = sorted(path.name for path in cache.iterdir())
            assert stored, "the first run stored no program"
        outputs.append(out.read_bytes())
    assert sorted(path.name for path in cache.iterdir()) == stored  # the second run compiled nothing new
    assert outputs[0] == outputs[1]
