"""The malloc thresholds that importing jdem fixes where the C library is glibc (jdem/__init__.py).

Each check runs in a fresh interpreter, which allocates and frees a 24 MiB block (glibc's default then
raises its mmap threshold to 24 MiB and its trim threshold to 48 MiB), then a 16 MiB block, and prints
by how much its resident memory fell when the 16 MiB block was freed: with the fixed thresholds the block
was mapped on its own and goes back to the system; with glibc's default it stays in the heap.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

import jdem

pytestmark = pytest.mark.skipif(not jdem._c_library().startswith("glibc"), reason="glibc's malloc only")

FREED_MIB = (
    "import os, sys, numpy as np\n"
    "if sys.argv[1] == 'jdem': import jdem\n"
    "def resident_MiB():\n"
    "    with open('/proc/self/statm') as statm: return int(statm.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2**20\n"
    "first = np.ones(24 * 2**20 // 8); del first\n"
    "block = np.ones(16 * 2**20 // 8)\n"
    "before = resident_MiB(); del block\n"
    "print(before - resident_MiB())\n"
)


def freed_MiB(imports: str, **environment: str) -> float:
    clean = {key: value for key, value in os.environ.items() if key not in jdem.MALLOC_THRESHOLD_VARIABLES}
    result = subprocess.run([sys.executable, "-c", FREED_MIB, imports], capture_output=True, text=True, timeout=120,
                            env=clean | environment)
    assert result.returncode == 0, result.stderr
    return float(result.stdout)


def test_with_jdem_a_freed_large_block_goes_back_to_the_system_and_without_it_stays() -> None:
    assert freed_MiB("jdem") > 15.0
    assert freed_MiB("numpy only") < 1.0  # glibc's default, which the fixed thresholds change


def test_thresholds_the_environment_sets_are_kept() -> None:
    assert freed_MiB("jdem", MALLOC_MMAP_THRESHOLD_=str(64 * 2**20), MALLOC_TRIM_THRESHOLD_=str(128 * 2**20)) < 1.0
    assert freed_MiB("jdem", MALLOC_MMAP_THRESHOLD_=str(128 * 1024)) > 15.0
