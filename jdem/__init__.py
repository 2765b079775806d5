"""jdem: a differentiable discrete element method in JAX for cohesive powders.

Importing jdem enables 64-bit floats in JAX: positions and contact histories
need float64 (spec section 6); float32 is chosen explicitly where it is shown
to hold. It does so without importing JAX, so that h5py-only readers of jdem's
files (`jdem.runs.run_file`, `jdem.runs.fields_file`) start fast and need no JAX: if JAX is
already imported the flag is set now, otherwise through `JAX_ENABLE_X64`,
which JAX reads when it is first imported.

It also turns off XLA:CPU's YNNPACK fusions (`--xla_cpu_experimental_ynn_fusion_type=`) unless
`XLA_FLAGS` already sets that flag: they turn the contact law's reductions over three vector
components into library calls that made a step 1.5x slower (docs/performance.md). XLA reads
`XLA_FLAGS` when its first backend starts, so this holds if jdem is imported before JAX first runs.

And it turns on JAX's persistent compilation cache in `$XDG_CACHE_HOME/jdem/xla` (default
`~/.cache/jdem/xla`, at most 2 GiB, least recently used entries dropped first) for programs that take
at least 0.1 s to compile, unless `JAX_COMPILATION_CACHE_DIR` names another folder: a run, a resume
or a calibration that compiles the same program as an earlier process loads it instead (the
calibration cell's start-up went from 28.7 s to 5.7 s on a loaded machine, docs/performance.md). A cached program is
the same executable, so results are bitwise those of a fresh compile. `JAX_ENABLE_COMPILATION_CACHE=false`
turns it off; `JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS` and `JAX_COMPILATION_CACHE_MAX_SIZE`
(bytes) override the two limits.

And, where the C library is glibc, it fixes malloc's mmap and trim thresholds at 128 KiB
(`mallopt(M_MMAP_THRESHOLD)`, `mallopt(M_TRIM_THRESHOLD)`) unless `MALLOC_MMAP_THRESHOLD_` or
`MALLOC_TRIM_THRESHOLD_` set them: every larger block is mapped on its own and given back to the system
when freed. glibc's default raises the threshold to the size of each large block freed (up to 32 MiB), so
that XLA's per-call buffers, freed and allocated again in other sizes, pile up in the heap: on the settled
bed of 98,000 particles the peak resident memory fell from 876 to 597 MiB with this, and the run was not
slower (docs/performance.md, "The scaling from 10³ to 10⁵ particles"). It holds for the blocks allocated after jdem's import, so
import jdem before the first large arrays.
"""

import ctypes
import os
import sys

if "jax" in sys.modules:
    sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    os.environ["JAX_ENABLE_X64"] = "1"

NO_YNN_FUSION_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
if "xla_cpu_experimental_ynn_fusion_type" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {NO_YNN_FUSION_FLAG}".strip()

COMPILATION_CACHE_DIR = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "jdem", "xla")
COMPILATION_CACHE_DEFAULTS = {  # environment variable: (its default, the value JAX's option takes)
    "JAX_COMPILATION_CACHE_DIR": (COMPILATION_CACHE_DIR, COMPILATION_CACHE_DIR),
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": ("0.1", 0.1),
    "JAX_COMPILATION_CACHE_MAX_SIZE": (str(2 * 1024**3), 2 * 1024**3),
}
for name, (text, value) in COMPILATION_CACHE_DEFAULTS.items():
    if name not in os.environ:
        os.environ[name] = text
        if "jax" in sys.modules:
            sys.modules["jax"].config.update(name.lower(), value)

MALLOC_THRESHOLD_BYTES = 128 * 1024
MALLOC_THRESHOLD_VARIABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's <malloc.h>


def _c_library() -> str:
    """The C library's name and version ("glibc 2.36"), or "" where the system does not say."""
    try:
        return os.confstr("CS_GNU_LIBC_VERSION") or ""
    except (ValueError, OSError):
        return ""


def _fix_malloc_thresholds() -> None:
    """glibc's mmap and trim thresholds at `MALLOC_THRESHOLD_BYTES`, unless the environment sets either."""
    if _c_library().startswith("glibc") and not any(name in os.environ for name in MALLOC_THRESHOLD_VARIABLES):
        libc = ctypes.CDLL(None)
        for option in (M_MMAP_THRESHOLD, M_TRIM_THRESHOLD):
            libc.mallopt(option, MALLOC_THRESHOLD_BYTES)


_fix_malloc_thresholds()

__version__ = "0.1.0"
