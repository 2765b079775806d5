"""A small shear tester that fills, consolidates and shears in seconds, for the tests of the tester and of the
calibration against a tester's data: 60° sector of 10–20 mm, 120 free particles, gravity × 10 for the fill,
the trough at 2 1/s, dt = 3.6 µs, chunks of 50 steps, a program of milliseconds."""

from __future__ import annotations

from pathlib import Path

TIME_STEP_S = 3.6e-6
STEPS_PER_CHUNK = 50
CHUNK_S = TIME_STEP_S * STEPS_PER_CHUNK


def small_tester_table(fill_path: Path, **program: object) -> dict:
    """The config table of the small cell, filled into (or from) `fill_path`, with a short program."""
    return {
        "scenario": "shear_tester",
        "run": {"particle_count": 120, "seed": 3, "time_step_s": TIME_STEP_S, "steps_per_chunk": STEPS_PER_CHUNK},
        "cell": {"inner_radius_m": 0.010, "outer_radius_m": 0.020, "sector_angle_deg": 60.0,
                 "rotation_frequency_per_s": 2.0, "filling_gravity_scale": 10.0},
        "program": {
            "preshear_stress_Pa": 300.0, "shear_stresses_Pa": [100.0, 200.0], "consolidation_duration_s": 0.005,
            "preshear_min_duration_s": 0.004, "preshear_max_duration_s": 0.006, "steady_window_s": 0.002,
            "relax_max_duration_s": 0.002, "unload_duration_s": 0.002, "shear_duration_s": 0.004,
            "peak_window_s": 0.001, **program,
        },
        "filling": {"file": str(fill_path), "max_duration_s": 0.08, "adhesive_over_elastic": 0.0},
        "contact": {"adhesive_over_elastic": 0.2, "friction_coefficient": 0.3},
    }
