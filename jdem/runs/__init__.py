"""Files and long runs: run, fields and checkpoint files, the driver that runs a config in chunks
with checkpoints and resume, cost estimates, and reading a run back for the analysis.

Importing this package imports no JAX (h5py-only readers start fast).
"""
