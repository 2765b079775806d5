"""The ring shear tester (`jdem shear-test`): the servo lid, the load program, bad configs and a bitwise resume.

A small cell (Ri = 10 mm, Ro = 20 mm, a 60° sector, 120 free particles, gravity × 10 while filling so that a
0.08 s fill settles the bed; dt = 3.6 µs, chunks of 50 steps) runs a short program in a few seconds.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w

from jdem.cli import main
from jdem.errors import ConfigError
from jdem.runs import shear_test
from jdem.runs.checkpoint import read_checkpoint_file
from jdem.runs.csv_files import YIELD_LOCUS_CSV_COLUMNS
from jdem.scenarios import parse_config
from jdem.scenarios import shear_tester
from jdem.simulate.engine import initialize, run_chunk
from jdem.simulate.servo_lid import LidState
from small_tester import CHUNK_S, STEPS_PER_CHUNK, small_tester_table

@pytest.fixture(scope="module")
def fill_path(tmp_path_factory) -> Path:
    """The small cell's filling, computed once for the module."""
    path = tmp_path_factory.mktemp("fill") / "fill.npz"
    shear_tester.build(parse_config(small_tester_table(path)), show_progress=False)
    return path


def write(folder: Path, table: dict) -> Path:
    path = folder / "tester.toml"
    path.write_text(tomli_w.dumps(table))
    return path


# --- the load program -----------------------------------------------------------------------------------------


def test_load_program_consolidates_then_preshears_relaxes_unloads_and_shears_for_every_point():
    program = parse_config(small_tester_table(Path("unused.npz"), shear_stresses_Pa=[60.0, 120.0, 180.0, 240.0])).program
    phases = shear_tester.load_program(program, CHUNK_S)
    assert [p.kind for p in phases] == ["consolidate"] + 4 * ["preshear", "relax", "unload", "shear"]
    assert [p.point for p in phases] == [-1] + [i for i in range(4) for _ in range(4)]
    assert [p.rotation_direction for p in phases[:5]] == [0, 1, -1, 0, 1]
    assert [p.target_stress_Pa for p in phases[1:5]] == [300.0, 300.0, 60.0, 60.0]
    assert phases[0].min_chunks == phases[0].max_chunks == math.ceil(0.005 / CHUNK_S - 1e-9)
    preshear = phases[1]
    assert (preshear.min_chunks, preshear.max_chunks) == (math.ceil(0.004 / CHUNK_S), math.ceil(0.006 / CHUNK_S))


def test_a_preshear_ends_when_its_last_two_windows_agree_and_a_relax_when_tau_is_off():
    program = parse_config(small_tester_table(Path("unused.npz"))).program
    preshear, relax = shear_tester.load_program(program, CHUNK_S)[1:3]
    window = math.ceil(program.steady_window_s / CHUNK_S)
    rising = np.linspace(10.0, 100.0, preshear.min_chunks)
    assert not shear_tester.phase_is_done(preshear, rising, program, CHUNK_S)  # the windows differ by far more than 5 %
    rows = max(preshear.min_chunks, 2 * window)
    level = np.concatenate([rising[: rows - 2 * window], np.full(2 * window, 100.0)])
    level[-1] = 100.0 + 5.0 * window  # the last window's mean is 105: 4.8 % of it above the one before
    assert shear_tester.phase_is_done(preshear, level, program, CHUNK_S)
    level[-1] = 100.0 + 5.6 * window  # 105.6: 5.3 %
    assert not shear_tester.phase_is_done(preshear, level, program, CHUNK_S)
    flat = np.full(preshear.min_chunks - 1, 100.0)
    assert not shear_tester.phase_is_done(preshear, flat, program, CHUNK_S)  # shorter than its minimum
    assert shear_tester.phase_is_done(preshear, np.linspace(0.0, 1e3, preshear.max_chunks), program, CHUNK_S)  # its longest
    assert not shear_tester.phase_is_done(relax, np.array([50.0, 3.0]), program, CHUNK_S)
    assert shear_tester.phase_is_done(relax, np.array([50.0, -0.5]), program, CHUNK_S)


def test_a_shear_to_failure_stops_once_tau_has_fallen_past_its_peak():
    program = parse_config(small_tester_table(Path("unused.npz"), peak_drop_fraction=0.1)).program
    shear = shear_tester.load_program(program, CHUNK_S)[4]
    window = math.ceil(program.peak_window_s / CHUNK_S)
    rise = np.linspace(0.0, 100.0, 10)
    assert not shear_tester.phase_is_done(shear, rise, program, CHUNK_S)
    falling = np.concatenate([rise, np.full(window, 100.0), np.full(window, 91.0)])  # 9 % below the peak
    assert not shear_tester.phase_is_done(shear, falling, program, CHUNK_S)
    falling[-1] = 80.0  # the last window's mean now lies more than 10 % below the largest
    assert shear_tester.phase_is_done(shear, falling, program, CHUNK_S)


# --- bad configs ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"shear_stresses_Pa": [150.0, 300.0]}, "program.shear_stresses_Pa[1]"),
        ({"shear_stresses_Pa": [-10.0, 100.0]}, "program.shear_stresses_Pa[0]"),
        ({"shear_stresses_Pa": [150.0]}, "program.shear_stresses_Pa"),
        ({"preshear_stress_Pa": 0.0}, "program.preshear_stress_Pa"),
        ({"preshear_min_duration_s": 0.0}, "program.preshear_min_duration_s"),
        ({"preshear_max_duration_s": 0.003}, "program.preshear_max_duration_s"),
    ],
)
def test_a_bad_program_exits_2_naming_the_key_and_writes_nothing(tmp_path, capsys, change, key):
    config = write(tmp_path, small_tester_table(tmp_path / "fill.npz", **change))
    out = tmp_path / "out"
    assert main(["shear-test", str(config), "--out", str(out), "--no-progress"]) == 2
    message = capsys.readouterr().err.strip()
    assert key in message and len(message.splitlines()) == 1
    assert not out.exists() and not (tmp_path / "fill.npz").exists()


def test_a_program_without_a_preshear_stress_or_with_a_duration_is_refused(tmp_path):
    table = small_tester_table(tmp_path / "fill.npz")
    del table["program"]["preshear_stress_Pa"]
    with pytest.raises(ConfigError, match="program.preshear_stress_Pa"):
        parse_config(table)
    table = small_tester_table(tmp_path / "fill.npz")
    table["run"]["duration_s"] = 1.0
    with pytest.raises(ConfigError, match="run.duration_s"):
        parse_config(table)


def test_jdem_run_refuses_a_shear_tester_config(tmp_path, capsys):
    config = write(tmp_path, small_tester_table(tmp_path / "fill.npz"))
    assert main(["run", str(config), "--out", str(tmp_path / "run.h5"), "--no-progress"]) == 2
    assert "jdem shear-test" in capsys.readouterr().err


# --- the servo ------------------------------------------------------------------------------------------------


def test_a_lid_clear_of_the_sample_falls_as_the_servo_equation_says(fill_path):
    """Before it touches the sample, M dv/dt = −σ A − M γ v: z(t) = z0 − v_t (t − (1 − e^(−γt))/γ), v_t = σA/(Mγ)."""
    config = parse_config(small_tester_table(fill_path) | {"servo": {"initial_gap_over_mean_radius": 4.0, "damping_per_s": 200.0}})
    tester = shear_tester.build(config, show_progress=False)
    lid = tester.lid
    state = initialize(tester.system, tester.law, tester.particles, tester.initial_position_m, lid=LidState(jnp.asarray(200.0)))
    system, particles = tester.system, tester.particles_turning(0)
    start_z = tester.lid_height_m(np.asarray(state.motion.position_m))
    terminal = 200.0 * lid.area_m2 / (lid.mass_kg * lid.damping_per_s)
    for _ in range(10):
        system, state, _, diagnostics = run_chunk(system, state, tester.law, particles, STEPS_PER_CHUNK)
        assert float(diagnostics.lid_force_N[2]) == 0.0  # still clear of the sample
    t = float(state.time_s)
    gamma = lid.damping_per_s
    expected_drop = terminal * (t - (1.0 - math.exp(-gamma * t)) / gamma)
    drop = start_z - tester.lid_height_m(np.asarray(state.motion.position_m))
    assert drop == pytest.approx(expected_drop, rel=2e-3)
    assert float(state.motion.velocity_m_per_s[lid.first_particle, 2]) == pytest.approx(-terminal * (1 - math.exp(-gamma * t)), rel=2e-3)
    rows = np.asarray(state.motion.position_m)[lid.rows]
    assert np.ptp(rows[:, 2]) == 0.0  # one rigid body
    assert np.array_equal(rows[:, :2], tester.initial_position_m[lid.rows, :2])  # at rest in x and y


def test_the_servo_holds_the_set_stress_on_a_static_bed(fill_path):
    """Consolidated at 200 Pa with the trough at rest, the lid's mean σ over the last 20 ms is within 2 % of
    200 Pa and the lid does not drift: its mean heights over the last two 10 ms differ by less than 0.5 % of
    the mean radius."""
    tester = shear_tester.build(parse_config(small_tester_table(fill_path)), show_progress=False)
    state = initialize(tester.system, tester.law, tester.particles, tester.initial_position_m, lid=LidState(jnp.asarray(200.0)))
    system, particles = tester.system, tester.particles_turning(0)
    stresses, heights = [], []
    for _ in range(round(0.1 / CHUNK_S)):
        system, state, _, diagnostics = run_chunk(system, state, tester.law, particles, STEPS_PER_CHUNK)
        stresses.append(tester.normal_stress_Pa(np.asarray(diagnostics.lid_force_N)))
        heights.append(tester.lid_height_m(np.asarray(state.motion.position_m)))
    last = round(0.02 / CHUNK_S)
    assert np.mean(stresses[-last:]) == pytest.approx(200.0, rel=0.02)
    half = last // 2
    assert abs(np.mean(heights[-half:]) - np.mean(heights[-2 * half : -half])) < 5e-3 * 1.1e-3


# --- the test end to end, its outputs and its resume ----------------------------------------------------------


def interrupt_after(monkeypatch: pytest.MonkeyPatch, chunks: int) -> None:
    """SIGINT this process during the `chunks`-th chunk of `jdem.runs.shear_test` (its handler then checkpoints)."""
    count = {"chunks": 0}
    real = shear_test.run_chunk

    def counted(*args, **kwargs):
        count["chunks"] += 1
        if count["chunks"] == chunks:
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(shear_test, "run_chunk", counted)


def test_shear_test_writes_its_yield_locus_and_an_interrupted_test_resumes_bitwise(tmp_path, fill_path, monkeypatch):
    config = write(tmp_path, small_tester_table(fill_path))
    reference = tmp_path / "reference"
    assert main(["shear-test", str(config), "--out", str(reference), "--no-progress"]) == 0
    rows = list(csv_rows(reference / "yield_locus.csv"))
    assert rows[0] == list(YIELD_LOCUS_CSV_COLUMNS) and len(rows) == 3  # the header and two points
    report = json.loads((reference / "yield_locus.json").read_text())
    assert len(report["points"]) == 2 and report["fit"]["point_count"] == 2
    # this program is far too short for a physical locus: a fit that falls with σ has no Mohr analysis, and says so
    assert (report["mohr"] is None) == bool(report["problem"])
    if report["mohr"] is not None:
        for key in ("major_consolidation_stress_Pa", "unconfined_yield_strength_Pa", "flow_function",
                    "effective_friction_angle_deg", "friction_angle_lin_deg", "steady_flow_friction_angle_deg", "cohesion_Pa"):
            assert key in report["mohr"]
    assert (reference / "yield_locus.png").stat().st_size > 10_000
    record, _ = read_checkpoint_file(reference / "shear_test.checkpoint.h5")
    phases = record["records/phase"]
    assert np.all(np.diff(phases) >= 0) and set(phases) == set(range(9))  # every phase ran, in order

    out = tmp_path / "interrupted"
    interrupt_after(monkeypatch, 40)  # in the pre-shear
    assert main(["shear-test", str(config), "--out", str(out), "--no-progress"]) == 130
    assert not (out / "yield_locus.csv").exists()
    monkeypatch.undo()
    assert main(["shear-test", str(config), "--out", str(out), "--resume", "--no-progress"]) == 0
    final, reference_final = (read_checkpoint_file(path / "shear_test.checkpoint.h5")[0] for path in (out, reference))
    assert final.keys() == reference_final.keys()
    for name in final:
        assert np.array_equal(final[name], reference_final[name]), name
    assert (out / "yield_locus.csv").read_bytes() == (reference / "yield_locus.csv").read_bytes()
    assert main(["shear-test", str(config), "--out", str(out), "--no-progress"]) == 2  # exists: --force or --resume


def csv_rows(path: Path):
    with path.open(newline="") as handle:
        yield from csv.reader(handle)


# --- the forward map of a lid window ----------------------------------------------------------------------------


def test_the_lid_window_map_measures_what_the_run_measures_and_its_tangents_match_finite_differences(fill_path):
    """The window's mean lid force and torque equal a chunk's (same steps, same kernels); in float64 with the JAX
    law, the forward-mode derivative of the window's mean torque in log(kc/k2) and logit(μ) matches central
    differences through the same 200-step window to 1e-4 (a sheared sample: 40 chunks of pre-shear first)."""
    import dataclasses

    import jax

    from jdem.forward import make_lid_window_map

    tester = shear_tester.build(parse_config(small_tester_table(fill_path)), show_progress=False)
    system = tester.system
    state = initialize(system, tester.law, tester.particles, tester.initial_position_m, lid=LidState(jnp.asarray(300.0)))
    particles = tester.particles_turning(1)
    for _ in range(40):
        system, state, _, _ = run_chunk(system, state, tester.law, particles, STEPS_PER_CHUNK)
    system = dataclasses.replace(system, contact_implementation="jax")  # the window: the JAX law, which has tangents
    steps = 200
    window = jax.jit(make_lid_window_map(system, steps))
    result = window(state, tester.law, particles)
    _, reference_state, _, diagnostics = run_chunk(system, state, tester.law, particles, steps)
    assert np.allclose(np.asarray(result.lid_force_N), np.asarray(diagnostics.lid_force_N), rtol=1e-12, atol=1e-15)
    assert float(result.lid_axial_torque_Nm) == pytest.approx(float(diagnostics.lid_axial_torque_Nm), rel=1e-12)
    assert not bool(result.overflow)

    k2 = float(tester.law.spring.elastic_stiffness_N_per_m)
    kc_over_k2 = float(tester.law.adhesion.adhesive_stiffness_N_per_m) / k2
    mu = float(tester.law.tangential.friction_coefficient)
    z0 = jnp.array([math.log(kc_over_k2), math.log(mu / (1.0 - mu))])

    def torque(z):
        law = tester.law.with_adhesion_and_friction(k2 * jnp.exp(z[0]), jax.nn.sigmoid(z[1]))
        return window(state, law, particles).lid_axial_torque_Nm

    for axis in range(2):
        direction = jnp.zeros(2).at[axis].set(1.0)
        _, tangent = jax.jvp(torque, (z0,), (direction,))
        h = 1e-5
        difference = (torque(z0 + h * direction) - torque(z0 - h * direction)) / (2 * h)
        assert float(tangent) == pytest.approx(float(difference), rel=1e-4, abs=1e-9)
        assert abs(float(tangent)) > 0.0
