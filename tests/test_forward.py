"""The forward map (jdem.forward): equal to `jdem run` + `jdem fields` + `jdem locus` on the same window,
AD gradients against central finite differences (float64), vmap over parameter sets, overflow handling.

One small adhesive ring cell (`tests.small_ring`: 60° sector, 120 free particles, kc/k2 = 1/5) is filled
for 0.016 s and sheared by the CLI for 0.0036 s; its checkpoint is the start of the windows.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jdem  # noqa: F401  (float64)
from jdem.analysis.coarse_graining import CellBounds, Kernel, ToroidalFields, ToroidalGrid
from jdem.analysis.locus import fit_parabolic_locus, select_locus_points
from jdem.cli import main
from jdem.errors import ConfigError
from jdem.forward import WindowSpec, jitted_window_map, make_window_map, run_window
from jdem.pytree import replace
from jdem.runs.fields_file import read_fields
from jdem.runs.checkpoint import read_checkpoint_file, read_checkpoint_image
from jdem.runs.restart import Restart, load_restart, load_restart_and_digest
from jdem.runs.run_file import CorruptFileError, open_run

from small_ring import STEPS_PER_CHUNK, TIME_STEP_S, sheared_small_ring

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("forward")]  # one worker builds the cell

START_STEPS = 1000  # the checkpoint the windows start from
WINDOW_STEPS = 400  # the window compared with the CLI
MIN_STRAIN_RATE_PER_S = 0.5


@dataclasses.dataclass(frozen=True)
class Pipeline:
    restart: Restart
    run: Path
    fields: Path
    locus_csv: Path
    grid: ToroidalGrid
    kernel: Kernel
    bounds: CellBounds


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> Pipeline:
    folder = tmp_path_factory.mktemp("forward")
    config, run = sheared_small_ring(folder, START_STEPS)
    start = folder / "start.checkpoint.h5"
    shutil.copy(folder / "run.checkpoint.h5", start)
    end_s = (START_STEPS + WINDOW_STEPS) * TIME_STEP_S
    assert main(["run", str(config), "--out", str(run), "--resume", "--until", repr(end_s), "--no-progress"]) == 0
    fields, locus_csv = folder / "fields.h5", folder / "locus.csv"
    after_start_s = (START_STEPS + 0.5) * TIME_STEP_S  # the snapshots after the start, as the window's frames
    assert main(["fields", str(run), "--from", repr(after_start_s), "--out", str(fields), "--no-progress"]) == 0
    assert main(["locus", str(fields), "--min-strain-rate", str(MIN_STRAIN_RATE_PER_S), "--out", str(locus_csv)]) == 0
    setup = read_fields(fields).setup
    grid = ToroidalGrid(
        setup.sector_angle_rad,
        (float(setup.radial_edges_m[0]), float(setup.radial_edges_m[-1])),
        (float(setup.height_edges_m[0]), float(setup.height_edges_m[-1])),
        len(setup.radial_edges_m) - 1,
        len(setup.height_edges_m) - 1,
    )
    kernel = Kernel.gaussian(setup.kernel_radial_width_m, setup.kernel_height_width_m)
    bounds = CellBounds(setup.wall_inner_radius_m, setup.wall_outer_radius_m, setup.wall_bottom_m)
    return Pipeline(load_restart(start), run, fields, locus_csv, grid, kernel, bounds)


def _spec(pipeline: Pipeline, steps: int, steps_per_frame: int, **options) -> WindowSpec:
    return WindowSpec(steps, steps_per_frame, pipeline.grid, pipeline.bounds, MIN_STRAIN_RATE_PER_S, **options)


def _law(restart: Restart, parameters: jax.Array):
    """The restart's law with kc (N/m) and μ from `parameters` = (kc, μ)."""
    return restart.law.with_adhesion_and_friction(parameters[0], parameters[1])


def _parameters(restart: Restart) -> jax.Array:
    return jnp.array([restart.law.adhesion.adhesive_stiffness_N_per_m, restart.law.tangential.friction_coefficient])


def test_the_window_equals_run_fields_and_locus_on_the_same_window(pipeline: Pipeline) -> None:
    restart = pipeline.restart
    spec = _spec(pipeline, WINDOW_STEPS, STEPS_PER_CHUNK)
    _, result = run_window(restart.system, spec, pipeline.kernel, restart.state, restart.law, restart.particles)
    with open_run(pipeline.run) as run:
        last = run.snapshot(run.snapshot_count - 1)
        # the same trajectory, to round-off (another compiled program: XLA may fuse the last half kick differently)
        np.testing.assert_allclose(np.asarray(result.state.motion.position_m), last.position_m, rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(np.asarray(result.state.motion.velocity_m_per_s), last.velocity_m_per_s, rtol=1e-12, atol=1e-16)
    stored = read_fields(pipeline.fields)
    assert int(result.sums.snapshot_count) == stored.setup.snapshot_times_s.size == WINDOW_STEPS // STEPS_PER_CHUNK
    for name, expected in stored.arrays.items():
        actual = np.asarray(getattr(result.fields, name))
        if expected.dtype == bool:
            np.testing.assert_array_equal(actual, expected, err_msg=name)
        else:  # round-off: the contacts are summed in another order (list slots against the file's rows)
            scale = max(float(np.max(np.abs(expected))), 1e-300)
            np.testing.assert_allclose(actual, expected, rtol=1e-10, atol=1e-12 * scale, err_msg=name)
    with open(pipeline.locus_csv) as handle:
        rows = list(csv.DictReader(handle))
    weight = np.asarray(result.locus.weight)
    assert 10 < len(rows) == int(weight.sum()) < weight.size  # a real selection
    chosen = weight == 1.0
    for column, values in (("pressure_Pa", result.locus.pressure_Pa), ("shear_stress_Pa", result.locus.shear_stress_Pa)):
        written = np.array([float(row[column]) for row in rows])  # the CSV holds 9 significant digits
        np.testing.assert_allclose(np.asarray(values)[chosen], written, rtol=1e-8, atol=1e-12, err_msg=column)
    points = select_locus_points(ToroidalFields(**stored.arrays), MIN_STRAIN_RATE_PER_S)  # what `jdem locus` fits
    np.testing.assert_allclose(np.asarray(result.locus.shear_stress_Pa)[chosen], points.shear_stress_Pa, rtol=1e-10)
    reference = fit_parabolic_locus(points.pressure_Pa, points.shear_stress_Pa, spec.pressure_scale_Pa)
    fit = result.fit
    for got, want in (
        (fit.friction, reference.friction),
        (fit.cohesion_Pa, reference.cohesion_Pa),
        (fit.friction_error, reference.friction_error),
        (fit.cohesion_error_Pa, reference.cohesion_error_Pa),
        (fit.rms_residual_Pa, reference.rms_residual_Pa),
    ):
        assert float(got) == pytest.approx(want, rel=1e-8)
    assert float(fit.point_count) == reference.point_count


GRADIENT_STEPS, GRADIENT_FRAME, GRADIENT_SEGMENT = 60, 10, 20


def _due_for_a_rebuild(restart: Restart):
    """The restart's state with particle 0's position at the last build moved up by the skin, so that the first
    step of a window from it rebuilds the list (the short window sees no rebuild of its own: in this sector the
    rotating glued grains cross the seam, which since b14a16c (2026-12-21) is no move for the rebuild test)."""
    contacts = restart.state.contacts
    moved = contacts.reference_position_m.at[0, 2].add(restart.system.contact_list.skin_m)
    return replace(restart.state, contacts=replace(contacts, reference_position_m=moved))


def _short_spec(pipeline: Pipeline) -> WindowSpec:
    """The short window of the gradient, vmap and overflow tests (one compilation shared by them)."""
    return _spec(pipeline, GRADIENT_STEPS, GRADIENT_FRAME, steps_per_checkpoint=GRADIENT_SEGMENT)


def test_gradients_of_the_fit_and_a_bin_match_central_differences_and_are_finite_at_contact_onset(pipeline: Pipeline) -> None:
    """d(μ*, c2, |τ_b|)/d(kc, μ) by reverse mode through checkpointed segments against central differences.

    The window crosses a contact-list rebuild and contacts open and close in it; relative step 1e-4.
    Measured: relative errors ≤ 2e-6 (most ≤ 1e-7). Then the same derivatives from a state whose every
    contact history is zero (each touching pair at onset: δ_max = 0, no spring) at kc = 0: finite.
    """
    restart = pipeline.restart
    start = _due_for_a_rebuild(restart)
    spec = _short_spec(pipeline)
    window = make_window_map(restart.system, spec, pipeline.kernel)
    primal_window = jitted_window_map(restart.system, spec, pipeline.kernel)
    parameters = _parameters(restart)
    primal = primal_window(start, _law(restart, parameters), restart.particles)
    assert not bool(primal.overflow) and not bool(primal.nonfinite)
    assert int(primal.state.contacts.rebuilds) > int(start.contacts.rebuilds)  # a rebuild inside the window
    weight = np.asarray(primal.locus.weight)
    assert weight.sum() >= 5
    chosen_bin = int(np.argmax(np.where(weight == 1.0, np.asarray(primal.locus.shear_stress_Pa), -np.inf)))

    def stacked(result) -> jax.Array:
        return jnp.stack([result.fit.friction, result.fit.cohesion_Pa, result.locus.shear_stress_Pa[chosen_bin]])

    jacobian = jax.jit(jax.jacrev(lambda theta, state: stacked(window(state, _law(restart, theta), restart.particles))))
    automatic = np.asarray(jacobian(parameters, start))
    assert np.all(np.isfinite(automatic)) and np.all(automatic != 0.0)

    def evaluated(theta: jax.Array) -> np.ndarray:
        return np.asarray(stacked(primal_window(start, _law(restart, theta), restart.particles)))

    step = 1e-4
    central = np.stack(
        [(evaluated(parameters.at[k].multiply(1 + step)) - evaluated(parameters.at[k].multiply(1 - step)))
         / (2 * step * float(parameters[k])) for k in range(2)],
        axis=1,
    )
    relative = np.abs(automatic - central) / np.abs(central)
    assert np.all(relative < 1e-4), relative

    contacts = start.contacts
    onset = replace(
        start,
        contacts=replace(contacts, history=jax.tree.map(jnp.zeros_like, contacts.history)),
        wall_history=jax.tree.map(jnp.zeros_like, start.wall_history),
    )
    at_onset = np.asarray(jacobian(jnp.array([0.0, float(parameters[1])]), onset))
    assert np.all(np.isfinite(at_onset)) and np.any(at_onset != 0.0)


def test_vmap_over_three_parameter_sets_equals_three_calls(pipeline: Pipeline) -> None:
    restart = pipeline.restart
    spec = _short_spec(pipeline)
    batch = jnp.array([[0.0, 0.01], [50.0, 0.1], [100.0, 0.5]])
    single = jitted_window_map(restart.system, spec, pipeline.kernel)
    batched_window = make_window_map(restart.system, spec, pipeline.kernel, batch_axis_name="batch")
    batched = jax.jit(
        jax.vmap(lambda theta: batched_window(restart.state, _law(restart, theta), restart.particles), axis_name="batch")
    )(batch)
    for member in range(3):
        alone = single(restart.state, _law(restart, batch[member]), restart.particles)
        for got, want in zip(
            (batched.fit.friction[member], batched.fit.cohesion_Pa[member], batched.locus.shear_stress_Pa[member],
             batched.state.motion.position_m[member]),
            (alone.fit.friction, alone.fit.cohesion_Pa, alone.locus.shear_stress_Pa, alone.state.motion.position_m),
        ):
            # a rebuild that one member needed is done for all: only the empty slots and the order of sums differ
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9, atol=1e-12)
    assert len({float(f) for f in batched.fit.friction}) == 3  # the parameters did change the results


def test_an_overflowing_window_is_reported_then_grown_and_redone(pipeline: Pipeline) -> None:
    """A cell capacity of one particle: the rebuild inside the window overflows (the start list is intact)."""
    restart = pipeline.restart
    start = _due_for_a_rebuild(restart)
    spec = _short_spec(pipeline)
    roomy_system, roomy = run_window(restart.system, spec, pipeline.kernel, start, restart.law, restart.particles)
    assert roomy_system.contact_list == restart.system.contact_list  # the roomy one did not need to grow
    tight = dataclasses.replace(restart.system, contact_list=dataclasses.replace(restart.system.contact_list, cell_capacity=1))
    # the cached map that run_window below uses too (one compilation for the tight system)
    reported = jitted_window_map(tight, spec, pipeline.kernel)(start, restart.law, restart.particles)
    assert bool(reported.overflow) and int(reported.needed_per_cell) > 1
    grown_system, grown = run_window(tight, spec, pipeline.kernel, start, restart.law, restart.particles)
    assert not bool(grown.overflow)
    assert grown_system.contact_list.cell_capacity >= int(reported.needed_per_cell)
    # the grown list is rebuilt at the window's start: the same contacts, summed in another order
    np.testing.assert_allclose(
        np.asarray(grown.locus.shear_stress_Pa), np.asarray(roomy.locus.shear_stress_Pa), rtol=1e-9, atol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(grown.state.motion.position_m), np.asarray(roomy.state.motion.position_m), rtol=1e-12, atol=1e-15
    )


@pytest.mark.parametrize(
    "changes, parameter",
    [
        ({"steps": 0}, "steps"),
        ({"steps_per_frame": 7}, "steps_per_frame"),
        ({"steps_per_checkpoint": 15}, "steps_per_checkpoint"),
        ({"min_strain_rate_per_s": float("nan")}, "min_strain_rate_per_s"),
        ({"pressure_scale_Pa": 0.0}, "pressure_scale_Pa"),
    ],
)
def test_a_bad_window_spec_names_the_parameter(changes: dict, parameter: str) -> None:
    options = dict(steps=60, steps_per_frame=10, grid=ToroidalGrid(1.0, (0.01, 0.02), (0.0, 0.01), 2, 2), bounds=None,
                   min_strain_rate_per_s=0.1) | changes
    with pytest.raises(ConfigError, match=parameter):
        WindowSpec(**options)


def test_the_default_segment_is_near_a_quarter_of_the_square_root_of_the_window() -> None:
    grid = ToroidalGrid(1.0, (0.01, 0.02), (0.0, 0.01), 2, 2)
    assert WindowSpec(10000, 50, grid, None, 0.1).segment_steps == 50  # √W/4 = 25 -> one frame
    assert WindowSpec(40000, 10, grid, None, 0.1).segment_steps == 50  # √W/4 = 50
    assert WindowSpec(400, 50, grid, None, 0.1).segment_steps == 50
    assert WindowSpec(60, 10, grid, None, 0.1, steps_per_checkpoint=30).segment_steps == 30


def test_load_restart_refuses_a_missing_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="checkpoint"):
        load_restart(tmp_path / "nothing.checkpoint.h5")


def test_a_restart_and_its_files_digest_come_from_one_read_and_are_the_checkpoints(pipeline: Pipeline, tmp_path: Path) -> None:
    start = pipeline.run.parent / "start.checkpoint.h5"
    restart, digest = load_restart_and_digest(start)
    assert digest == hashlib.sha256(start.read_bytes()).hexdigest()
    arrays, metadata = read_checkpoint_file(start)
    image_arrays, image_metadata, _ = read_checkpoint_image(start)
    assert image_metadata == metadata and image_arrays.keys() == arrays.keys()
    for name, values in arrays.items():
        np.testing.assert_array_equal(image_arrays[name], values, err_msg=name)
    for got, want in zip(jax.tree.leaves(restart.state), jax.tree.leaves(pipeline.restart.state)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    truncated = tmp_path / "truncated.checkpoint.h5"
    truncated.write_bytes(start.read_bytes()[:4096])
    with pytest.raises(CorruptFileError, match="truncated or corrupt"):
        load_restart_and_digest(truncated)
