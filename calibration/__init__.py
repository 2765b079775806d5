"""calibration: fitting the contact model's kc/k2 and μ to a measured termination locus.

The package sits above jdem (it may use everything in jdem except the command line, jdem.cli;
nothing in jdem imports it except the `jdem calibrate` command). It fits the parameters by
differentiating short windows of the simulation itself (`jdem.forward`). docs/calibration.md
describes the method and what it recovers.

- `calibration.targets`: `Target`, `read_target` (a locus from a CSV with named units; the CSV of
  `jdem locus` is one; errors name the file, row and column) and `binned` (equal-count pressure bins).
- `calibration.units`: `StressScaling` and `scaled`, the mapping of a tester's stresses to the
  model's that keeps stress × radius / k2 (and kc/k2, μ), never silent.
- `calibration.objective`: the parameter transforms (log kc/k2, logit μ), the NaN-free per-bin
  residuals of a window's locus against the target, and the relative weights of a target without
  standard deviations.
- `calibration.settings`: `CalibrationSettings`, the loop's options (no JAX).
- `calibration.optimizer`: the loop: forward windows to relax, windows with the forward-mode
  Jacobian of the residuals, the regressed Jacobian, the damped Gauss–Newton step as an optax
  transformation, the stopping rule and the estimate with its errors.
- `calibration.checkpoint`, `calibration.report`: the checkpoint after every iteration, and
  result.json, history.csv and calibration.png.
- `calibration.start`: the cached pre-sheared start of a calibration cell.
- `calibration.session`: one calibration from files to files, what `jdem calibrate` runs.
"""
