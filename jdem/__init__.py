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

__version__ = "0.1.0"
