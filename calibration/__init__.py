"""calibration: fitting the contact model's kc/k2 and μ to a measured termination locus.

The package sits above jdem (it may use everything in jdem except the command line, jdem.cli;
nothing in jdem imports it except a `jdem calibrate` command). It fits the parameters by
differentiating short windows of the simulation itself (`jdem.forward`), which no other DEM
tool does. Issue 12 of the tracker is its plan.

Here now:

- `calibration.targets`: `Target` and `read_target`, a locus read from a CSV with named units
  (the CSV of `jdem locus` is one), with errors naming the file, row and column.
- `calibration.units`: `StressScaling` and `scaled`, the mapping of a tester's stresses to the
  model's that keeps stress × radius / k2 (and kc/k2, μ), never silent.
- `calibration.objective`: the parameter transforms (log kc/k2, logit μ) and the NaN-free,
  differentiable misfit of a window's `LocusBins` against the target, per bin, with the
  per-bin residual vector for a Gauss–Newton uncertainty.

Still to come (issue 12): the optimiser (optax, each window continuing the last one's state,
noise averaged over windows or a vmapped ensemble, a coarse vmapped sweep to start near the
optimum, a stopping rule, standard errors and the kc–μ correlation), the window length W chosen
from the gradient benchmark, docs/calibration.md, the calibration cell preset with its cached
pre-sheared start, `jdem calibrate` (progress, checkpoints, resume, result.json, history.csv,
calibration.png), `jdem sweep` (vmapped, sharded over devices) and notebooks/03_calibration.ipynb.
"""
