"""A small adhesive ring cell that fills and shears in seconds, for the tests of the forward map and the calibration.

60° sector, 120 free particles, kc/k2 = 1/5, f_o = 2 1/s, gravity × 10 so that a short fill
(0.016 s) lands the bed; dt = 3.6 µs, chunks (and snapshots) of 50 steps.

`sheared_small_ring` starts from the packing that notebooks/03_calibration.ipynb keeps
(`KEPT_PACKING`, the cell's filling): the notebook shears and calibrates the same cell with the same
windows, so that it finds the programs that the tests of the calibration compiled in the suite's
compilation cache (it runs after them on their worker: the xdist group "calibration").
"""

from __future__ import annotations

from pathlib import Path

from jdem.cli import main

KEPT_PACKING = Path(__file__).resolve().parents[1] / "notebooks" / "data" / "small_ring_fill.npz"
TIME_STEP_S = 3.6e-6
STEPS_PER_CHUNK = 50


def small_ring_config(fill_path: Path, steps: int) -> str:
    """The TOML of the cell, filled into (or from) `fill_path`, sheared for `steps` steps."""
    return f"""
scenario = "ring_cell"
[run]
particle_count = 120
seed = 3
duration_s = {steps * TIME_STEP_S!r}
time_step_s = {TIME_STEP_S!r}
steps_per_chunk = {STEPS_PER_CHUNK}
snapshot_interval_s = {STEPS_PER_CHUNK * TIME_STEP_S!r}
[ring]
inner_radius_m = 0.010
split_radius_m = 0.020
outer_radius_m = 0.026
sector_angle_deg = 60.0
rotation_frequency_per_s = 2.0
gravity_scale = 10.0
[filling]
file = "{fill_path}"
max_duration_s = 0.016
[contact]
adhesive_over_elastic = 0.2
"""


def sheared_small_ring(folder: Path, steps: int) -> tuple[Path, Path]:
    """`jdem run` of the cell from the kept packing for `steps` steps in `folder`: (config file, run file;
    its checkpoint beside it)."""
    config = folder / "cell.toml"
    config.write_text(small_ring_config(KEPT_PACKING, steps))
    run = folder / "run.h5"
    assert main(["run", str(config), "--out", str(run), "--no-progress"]) == 0
    return config, run
