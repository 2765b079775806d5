"""calibration: fitting the contact model's kc/k2 and μ to a termination locus and a ring shear tester's data.

The package sits above jdem (it may use everything in jdem except the command line, jdem.cli;
nothing in jdem imports it except the `jdem calibrate` command). It fits the parameters by
differentiating short windows of the simulation itself (`jdem.forward`). docs/calibration.md
describes its use and what it recovers, docs/calibration_method.md the method.

- `calibration.targets`: `Target`, `read_target` (a termination locus from a CSV with named units; the
  CSV of `jdem locus` is one; errors name the file, row and column) and `binned` (equal-count pressure bins).
- `calibration.tester_targets`: a tester's yield loci (`jdem shear-test`'s CSV or a tester's export) and
  bulk densities, the kind of a target file from its header (`read_any_target`).
- `calibration.units`: `StressScaling` and `scaled`, the mapping of a tester's stresses to the
  model's that keeps stress × radius / k2 (and kc/k2, μ), never silent.
- `calibration.objective`: the parameter transforms (log kc/k2, logit μ), the NaN-free per-bin
  residuals of a window's locus against the target, and the relative weights of a target without
  standard deviations.
- `calibration.settings`: `CalibrationSettings`, the loop's options (no JAX).
- `calibration.optimizer`: the locus cell's part: forward windows to relax, windows with the forward-mode
  Jacobian of the residuals, the pooled locus and its groups, the damped Gauss–Newton step as an optax
  transformation.
- `calibration.tester_block`: the tester's part: pre-shear cells, a differentiated lid window, the
  yield points' branches.
- `calibration.regression`: the steady response regressed from the iterations, the windows' Jacobian as
  the prior.
- `calibration.loop`: one iteration over every target, the design, the stopping rule and the estimate.
- `calibration.identifiability`: what the data fix: the information per target and joint, the misfit
  profile, the verdict, the confidence regions.
- `calibration.checkpoint`, `calibration.report`: the checkpoint after every iteration, and
  result.json, history.csv and calibration.png.
- `calibration.start`: the cached pre-sheared start of a calibration cell.
- `calibration.session`: one calibration from files to files, what `jdem calibrate` runs.
"""
