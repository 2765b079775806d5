"""The ring shear cell's geometry, fixed wall layers, lattice filling and a short sheared run."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

import jdem  # noqa: F401
from jdem.cli import main
from jdem.config import from_mapping
from jdem.simulate.engine import initialize, run_chunk
from jdem.errors import ConfigError, FileWriteError
from jdem.scenarios import ring_cell
from jdem.scenarios.ring_geometry import RingGeometry, solid_fraction, wall_particles
from jdem.scenarios.ring_cell import (
    RingRunConfig, _particles, _system, expected_filling_height_m, fill, filling_key, make_cell, particles_for_height,
)
from small_ring import small_ring_config

TINY = {
    "run": {"duration_s": 0.01, "particle_count": 150, "seed": 3},
    "ring": {"inner_radius_m": 0.010, "split_radius_m": 0.020, "outer_radius_m": 0.026, "sector_angle_deg": 60.0,
             "rotation_frequency_per_s": 2.0},
}


def tiny_config(**ring) -> RingRunConfig:
    table = {key: dict(value) for key, value in TINY.items()}
    table["ring"].update(ring)
    return from_mapping(RingRunConfig, table)


def test_wall_rings_are_periodic_across_the_seam():
    geometry = RingGeometry(0.0147, 0.085, 0.110, math.pi / 2, 0.02, 0.1)
    position, rotation = wall_particles(geometry, 1.1e-3)
    radius = np.round(np.hypot(position[:, 0], position[:, 1]), 9)
    for key in np.unique(np.stack([radius, np.round(position[:, 2], 9)], axis=-1), axis=0):
        ring = (radius == key[0]) & (np.round(position[:, 2], 9) == key[1])
        phi = np.sort(np.arctan2(position[ring, 1], position[ring, 0]))
        gaps = np.diff(np.r_[phi, phi[0] + geometry.sector_angle_rad])  # the last gap crosses the seam
        np.testing.assert_allclose(gaps, gaps[0], rtol=1e-9)


def test_bottom_rings_do_not_straddle_the_split_and_rotate_outside_it():
    geometry = RingGeometry(0.0147, 0.085, 0.110, math.pi / 2, 0.02, 0.3)
    position, rotation = wall_particles(geometry, 1.1e-3)
    bottom = position[:, 2] == 0.0
    radius = np.hypot(position[bottom, 0], position[bottom, 1])
    inside = radius < geometry.split_radius_m
    assert np.all(radius[inside] <= geometry.split_radius_m - 1.1e-3 + 1e-12)
    assert np.all(radius[~inside] >= geometry.split_radius_m + 1.1e-3 - 1e-12)
    assert np.all(rotation[bottom][inside] == 0.0) and np.all(rotation[bottom][~inside] == 0.3)
    cylinder_radius = np.hypot(position[~bottom, 0], position[~bottom, 1])
    outer = np.isclose(cylinder_radius, geometry.outer_radius_m)
    assert np.all(rotation[~bottom][outer] == 0.3) and np.all(rotation[~bottom][~outer] == 0.0)


def test_lattice_has_no_overlap_even_through_the_seam():
    config = tiny_config()
    cell = make_cell(config)
    system = _system(config, cell, rotating=False, top_m=0.1)
    position = jnp.asarray(cell.lattice_position_m)
    image, _ = system.space.image(position[:, None, :], position[None, :, :])
    distance = np.linalg.norm(np.asarray(position[:, None, :] - image), axis=-1)
    reach = cell.radius_m[:, None] + cell.radius_m[None, :]
    np.fill_diagonal(distance, np.inf)
    both_fixed = cell.fixed[:, None] & cell.fixed[None, :]
    assert np.all((distance >= reach - 1e-12) | both_fixed)


SAMPLE_GEOMETRY = RingGeometry(inner_radius_m=0.02, split_radius_m=0.03, outer_radius_m=0.04, sector_angle_rad=math.radians(30.0),
                               wall_height_m=0.02, rotation_rad_per_s=0.0)
SAMPLE_RADII_M, SAMPLE_HEIGHTS_M = (0.02, 0.04), (0.0, 0.02)
SAMPLE_VOLUME_M3 = 0.5 * SAMPLE_GEOMETRY.sector_angle_rad * (0.04**2 - 0.02**2) * 0.02
SPHERE_RADIUS_M = 0.003


def sampled_volume_m3(position_m: list[list[float]], radius_m: list[float], samples: int = 400_000) -> tuple[float, float]:
    fraction, error = solid_fraction(np.array(position_m), np.array(radius_m), SAMPLE_GEOMETRY, SAMPLE_RADII_M, SAMPLE_HEIGHTS_M, samples)
    return fraction * SAMPLE_VOLUME_M3, error * SAMPLE_VOLUME_M3


def at_angle(radius_m: float, angle_rad: float, z_m: float) -> list[float]:
    return [radius_m * math.cos(angle_rad), radius_m * math.sin(angle_rad), z_m]


SPHERE_VOLUME_M3 = 4.0 / 3.0 * math.pi * SPHERE_RADIUS_M**3
LENS_DISTANCE_M = 0.004  # two spheres at this distance overlap in a lens of π (4a + d)(2a − d)² / 12
SOLID_CASES = {
    "one sphere inside": ([[at_angle(0.03, 0.25, 0.01)]], SPHERE_VOLUME_M3),
    "one sphere on the seam, its image inside": ([[at_angle(0.03, 0.0, 0.01)]], SPHERE_VOLUME_M3),
    "half a sphere below the bottom": ([[at_angle(0.03, 0.25, 0.0)]], 0.5 * SPHERE_VOLUME_M3),
    "two overlapping spheres count once": (
        [[at_angle(0.03, 0.2, 0.01), at_angle(0.03, 0.2, 0.01 + LENS_DISTANCE_M)]],
        2 * SPHERE_VOLUME_M3 - math.pi * (4 * SPHERE_RADIUS_M + LENS_DISTANCE_M) * (2 * SPHERE_RADIUS_M - LENS_DISTANCE_M) ** 2 / 12,
    ),
}


CENTRE = at_angle(0.03, 0.25, 0.01)
SMALL_GRID_M = 0.0008 * np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
SOLID_CASES["27 small spheres inside a big one add nothing"] = (
    [[CENTRE] + (np.array(CENTRE) + SMALL_GRID_M).tolist()], SPHERE_VOLUME_M3)  # near the centre the 8 nearest are small


@pytest.mark.parametrize("case", SOLID_CASES)
def test_solid_fraction_is_the_union_volume_of_the_spheres_in_the_region(case: str) -> None:
    """Analytic volumes within 4 standard errors (about 1 % here): images across the seam, cuts, overlaps, and
    a point with more than 8 centres within the largest radius (the neighbour search must widen)."""
    (positions,), expected_m3 = SOLID_CASES[case]
    radii = [SPHERE_RADIUS_M] + [0.0003] * (len(positions) - 1) if len(positions) > 2 else [SPHERE_RADIUS_M] * len(positions)
    volume_m3, error_m3 = sampled_volume_m3(positions, radii)
    assert abs(volume_m3 - expected_m3) < 4 * error_m3, (volume_m3, expected_m3, error_m3)


def test_expected_height_and_particles_for_height_are_inverse():
    config = tiny_config()
    height = expected_filling_height_m(config)
    assert particles_for_height(config, height) == config.run.particle_count
    area = math.radians(60.0) / 2 * (0.026**2 - 0.010**2)
    a_min, a_max = config.particles.radius_range_m
    mean_volume = 4 / 3 * math.pi * (a_max**4 - a_min**4) / (4 * (a_max - a_min))
    assert height == pytest.approx(150 * mean_volume / (0.6 * area))


def test_a_too_narrow_sector_is_a_config_error():
    config = tiny_config(sector_angle_deg=10.0)
    with pytest.raises(ConfigError, match="sector_angle_deg"):
        _system(config, make_cell(config), rotating=True, top_m=0.1)


def test_split_radius_outside_the_cell_is_a_config_error():
    with pytest.raises(ConfigError, match="ring.split_radius_m"):
        tiny_config(split_radius_m=0.03)


def filling_config(run_adhesion: float, filling_adhesion: float | None) -> RingRunConfig:
    """The tiny cell with gravity x 10 (a 0.012 s fill lands the bed), run kc/k2 and fill kc/k2 (None: the run's)."""
    table = {key: dict(value) for key, value in TINY.items()}
    table["ring"]["gravity_scale"] = 10.0
    table["contact"] = {"adhesive_over_elastic": run_adhesion}
    table["filling"] = {"max_duration_s": 0.012, "steps_per_chunk": 1000}
    if filling_adhesion is not None:
        table["filling"]["adhesive_over_elastic"] = filling_adhesion
    return from_mapping(RingRunConfig, table)


def test_filling_adhesion_fills_with_its_own_law_and_shares_that_fills_cache():
    """[filling] adhesive_over_elastic = 0 under an adhesive run fills exactly as the kc = 0 run does (and is cached
    under its key), not as the run's own adhesive law does."""
    adhesive_run_filled_without = filling_config(0.5, 0.0)
    without_adhesion = filling_config(0.0, None)
    with_adhesion = filling_config(0.5, None)
    assert filling_key(adhesive_run_filled_without) == filling_key(without_adhesion) != filling_key(with_adhesion)
    assert filling_key(filling_config(0.0, 0.0)) == filling_key(without_adhesion)
    cell = make_cell(without_adhesion)
    position_m, _ = fill(adhesive_run_filled_without, cell, show_progress=False)
    np.testing.assert_array_equal(position_m, fill(without_adhesion, cell, show_progress=False)[0])
    adhesive_position_m, _ = fill(with_adhesion, cell, show_progress=False)
    assert np.max(np.abs(adhesive_position_m - position_m)) > 1e-5  # the fill's law matters: the test can tell


def test_filling_adhesion_is_checked_against_the_contact_model():
    table = {key: dict(value) for key, value in TINY.items()}
    table["contact"] = {"model": "linear", "adhesive_over_elastic": 0.0}
    table["filling"] = {"adhesive_over_elastic": 0.1}
    with pytest.raises(ConfigError, match="filling.adhesive_over_elastic"):
        from_mapping(RingRunConfig, table)
    table["filling"] = {"adhesive_over_elastic": -0.1}
    with pytest.raises(ConfigError, match="filling.adhesive_over_elastic"):
        from_mapping(RingRunConfig, table)


def sheared_lattice(config: RingRunConfig):
    """(cell, system, particles, law, state): the cell's lattice at t = 0 with the outer parts turning."""
    cell = make_cell(config)
    top = float(cell.lattice_position_m[:, 2].max()) + 0.005
    system = _system(config, cell, rotating=True, top_m=top)
    particles = _particles(config, cell, rotating=True)
    law = config.contact.law()
    return cell, system, particles, law, initialize(system, law, particles, cell.lattice_position_m)


@pytest.fixture(scope="module")
def sheared_tiny_cell():
    """150 particles falling from the lattice while the outer parts turn fast (Ω = 4π rad/s), 3000 steps."""
    config = tiny_config()
    cell, system, particles, law, state = sheared_lattice(config)
    positions = [np.asarray(state.motion.position_m)]
    for _ in range(3):
        system, state, _, _ = run_chunk(system, state, law, particles, 1000)
        positions.append(np.asarray(state.motion.position_m))
    return config, cell, system, state, np.stack(positions)


def axial_angular_momentum(particles, state) -> float:
    """L_z of the free particles about the cell's axis (kg m²/s), computed in plain numpy."""
    x, v = np.asarray(state.motion.position_m), np.asarray(state.motion.velocity_m_per_s)
    w = np.asarray(state.motion.angular_velocity_rad_per_s)
    mass, inertia, free = np.asarray(particles.mass_kg), np.asarray(particles.inertia_kg_m2), ~np.asarray(particles.fixed)
    orbital = mass * (x[:, 0] * v[:, 1] - x[:, 1] * v[:, 0])
    return float(np.sum((orbital + inertia * w[:, 2])[free]))


def test_boundary_torques_account_for_the_change_of_angular_momentum():
    """dL_z/dt of the free particles = moving + resting boundary torque (gravity and the periodic seam add none).

    Particles fall from the lattice (gravity × 10, so that they land within a few thousand steps) onto the split
    bottom while the outer parts turn at Ω = 2π rad/s; the layers and the analytic walls push and drag them. Each
    chunk's mean torques times its duration must give the change of L_z over the chunk, to the integrator's
    bookkeeping error (measured: ≤ 1.5 %). Neither group alone does: a torque with the wrong sign, a missing group
    (layers or analytic walls) or a moment about the wrong point fails.
    """
    _, system, particles, law, state = sheared_lattice(tiny_config(rotation_frequency_per_s=1.0, gravity_scale=10.0))
    system, state, _, _ = run_chunk(system, state, law, particles, 1500)  # the fall, until the first contacts
    steps, alone_misses = 500, [0, 0]
    duration = steps * system.time_step_s
    for _ in range(8):
        before = axial_angular_momentum(particles, state)
        system, state, _, diagnostics = run_chunk(system, state, law, particles, steps)
        change = axial_angular_momentum(particles, state) - before
        moving, resting = float(diagnostics.moving_boundary_torque_Nm), float(diagnostics.resting_boundary_torque_Nm)
        impulse = (moving + resting) * duration
        scale = (abs(moving) + abs(resting)) * duration
        assert abs(change - impulse) <= 0.03 * max(abs(change), abs(impulse)) + 0.01 * scale
        for group, torque in enumerate((moving, resting)):
            alone_misses[group] += abs(change - torque * duration) > 0.2 * scale
    assert min(alone_misses) > 0, alone_misses  # both groups matter in some chunk


def test_no_progress_hides_the_filling_bar_too(tmp_path, capfd) -> None:
    """`jdem run --no-progress` of a ring cell that fills first shows no progress bar, the filling's neither
    (`build_scenario(config, show_progress)`; it showed the filling's until 2026-12-20)."""
    config = tmp_path / "cell.toml"
    config.write_text(small_ring_config(tmp_path / "fill.npz", 50))
    assert main(["run", str(config), "--out", str(tmp_path / "run.h5"), "--no-progress"]) == 0
    captured = capfd.readouterr()
    assert (tmp_path / "fill.npz").is_file() and "filled in" in captured.err
    assert "filling:" not in captured.err and "it/s" not in captured.err and "chunk/s" not in captured.err


def test_a_failed_write_of_the_filling_cache_stops_with_the_file_named_and_leaves_no_file(tmp_path, monkeypatch) -> None:
    """The settled packing is written to a temporary, fsynced and renamed; a failure (here a full disk at the
    fsync) is a `FileWriteError` naming the file and the OS error, and leaves neither the file nor the temporary."""
    table = {key: dict(value) for key, value in TINY.items()} | {"filling": {"file": str(tmp_path / "cache" / "fill.npz")}}
    config = from_mapping(RingRunConfig, table)
    cell = make_cell(config)
    monkeypatch.setattr(ring_cell, "fill", lambda config, cell, show_progress: (cell.lattice_position_m, 0.0))
    written = ring_cell._fill_and_cache(config, cell, show_progress=False)
    np.testing.assert_array_equal(np.load(tmp_path / "cache" / "fill.npz")["position_m"], written)
    (tmp_path / "cache" / "fill.npz").unlink()

    def full_disk(descriptor: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ring_cell.os, "fsync", full_disk)
    with pytest.raises(FileWriteError, match=r"filling cache .*fill\.npz failed: No space left on device \(errno 28, ENOSPC\)"):
        ring_cell._fill_and_cache(config, cell, show_progress=False)
    assert list((tmp_path / "cache").iterdir()) == []
