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
"""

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

__version__ = "0.1.0"
