"""Toroidal coarse graining on synthetic inputs with known answers (spec section 8, issue 5).

The expected values are computed here from the definitions (numpy, closed forms),
not from jdem's helpers, so that a wrong formula in the code makes a test fail.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jdem  # noqa: F401  (float64)
from jdem.contact.history import NormalBranch
from jdem.analysis.coarse_graining import (
    CellBounds,
    Frame,
    Kernel,
    ToroidalFields,
    ToroidalGrid,
    coarse_grain,
    combine,
    fields_from_sums,
    frame_sums,
    inside_fraction,
    kernel_fractions,
    make_frame,
    series_sums,
    stack_frames,
    stress_invariants,
)
from jdem.pytree import replace
from jdem.simulate.engine import ContactNetwork
from jdem.simulate.particles import Particles, spheres_from_masses
from jdem.simulate.space import PeriodicSector

QUARTER = math.pi / 2
SPACE = PeriodicSector(QUARTER, 0.0, 0.2, -0.01, 0.1)
DENSITY_KG_PER_M3 = 2000.0
GRAVITY_M_PER_S2 = 9.81


def sphere_mass_kg(radius_m: np.ndarray) -> np.ndarray:
    return DENSITY_KG_PER_M3 * 4.0 / 3.0 * math.pi * np.asarray(radius_m) ** 3


def cylindrical_basis(position_m: np.ndarray) -> np.ndarray:
    phi = math.atan2(position_m[1], position_m[0])
    return np.array([[math.cos(phi), math.sin(phi), 0.0], [-math.sin(phi), math.cos(phi), 0.0], [0.0, 0.0, 1.0]])


def rotate_z(vectors: np.ndarray, angle_rad: float) -> np.ndarray:
    cos, sin = math.cos(angle_rad), math.sin(angle_rad)
    rotation = np.array([[cos, -sin, 0.0], [sin, cos, 0.0], [0.0, 0.0, 1.0]])
    return np.asarray(vectors) @ rotation.T


def at_polar(radius_m: np.ndarray, phi_rad: np.ndarray, height_m: np.ndarray) -> np.ndarray:
    return np.stack([radius_m * np.cos(phi_rad), radius_m * np.sin(phi_rad), height_m], axis=-1)


def random_positions(rng: np.random.Generator, count: int, radius_range_m, height_range_m) -> np.ndarray:
    """Positions uniform in r, φ (over the quarter) and z."""
    radius, phi = rng.uniform(*radius_range_m, count), rng.uniform(0.0, QUARTER, count)
    return at_polar(radius, phi, rng.uniform(*height_range_m, count))


def motion_frame(position_m: np.ndarray, velocity_m_per_s: np.ndarray) -> Frame:
    """A snapshot without contacts (one empty slot)."""
    no_contacts = np.zeros((0, 2), np.int32), np.zeros(0), np.zeros(0), np.zeros((0, 3))
    return make_frame(position_m, velocity_m_per_s, *no_contacts, contact_capacity=1)


def all_free(radius_m: np.ndarray, mass_kg: np.ndarray | None = None) -> Particles:
    mass = sphere_mass_kg(radius_m) if mass_kg is None else mass_kg
    return spheres_from_masses(radius_m, mass)


def one_snapshot(frame: Frame, particles: Particles, grid: ToroidalGrid, kernel: Kernel, **options) -> ToroidalFields:
    return fields_from_sums(frame_sums(frame, particles, grid, kernel, SPACE), grid, kernel, **options)


# --- inputs -----------------------------------------------------------------------------------------


def test_make_frame_builds_the_engines_contact_network_padded_with_empty_slots():
    position = np.arange(9.0).reshape(3, 3)
    pairs, overlap, force, tangential = np.array([[0, 2]]), np.array([1e-5]), np.array([2e-3]), np.ones((1, 3))
    frame = make_frame(position, -position, pairs, overlap, force, tangential, 3, np.array([NormalBranch.LIMIT]), np.array([3e-5]))
    contacts = frame.contacts
    assert isinstance(contacts, ContactNetwork)
    np.testing.assert_array_equal(contacts.pairs, [[0, 2], [3, 3], [3, 3]])
    np.testing.assert_array_equal(contacts.overlap_m, [1e-5, 0.0, 0.0])
    np.testing.assert_array_equal(contacts.normal_force_N, [2e-3, 0.0, 0.0])
    np.testing.assert_array_equal(contacts.tangential_force_N, [[1.0] * 3, [0.0] * 3, [0.0] * 3])
    np.testing.assert_array_equal(contacts.branch, [NormalBranch.LIMIT, NormalBranch.NO_CONTACT, NormalBranch.NO_CONTACT])
    np.testing.assert_array_equal(contacts.max_overlap_m, [3e-5, 0.0, 0.0])
    assert contacts.branch.dtype == jnp.int8 and contacts.pairs.dtype == jnp.int32
    unknown = make_frame(position, -position, pairs, overlap, force, tangential).contacts
    assert unknown.branch.tolist() == [NormalBranch.NO_CONTACT] and unknown.max_overlap_m.tolist() == [0.0]
    stacked = stack_frames([frame, frame])
    assert stacked.position_m.shape == (2, 3, 3) and stacked.contacts.pairs.shape == (2, 3, 2)


def test_spheres_from_masses_are_solid_spheres_with_walls_at_rest():
    radius, mass = np.array([1e-3, 2e-3]), np.array([3e-6, 5e-6])
    particles = spheres_from_masses(radius, mass, np.array([False, True]))
    np.testing.assert_array_equal(particles.mass_kg, mass)
    np.testing.assert_allclose(particles.inertia_kg_m2, 0.4 * mass * radius**2, rtol=1e-15)
    assert particles.fixed.tolist() == [False, True] and particles.wall_rotation_rad_per_s.tolist() == [0.0, 0.0]
    assert spheres_from_masses(radius, mass).fixed.tolist() == [False, False]


# --- kernel ---------------------------------------------------------------------------------------


def test_kernel_fractions_sum_to_one_and_gaussian_width_is_its_standard_deviation():
    width = 1.5e-3
    edges = jnp.linspace(0.0, 0.05, 101)
    coordinate = jnp.asarray(np.random.default_rng(0).uniform(0.015, 0.035, 40))
    for kernel in (Kernel.bin(), Kernel.gaussian(width)):
        fractions = kernel_fractions(kernel, edges, coordinate, kernel.radial_width_m)
        np.testing.assert_allclose(np.sum(fractions, axis=1), 1.0, atol=1e-12)
    bins = kernel_fractions(Kernel.bin(), edges, coordinate, 0.0)
    np.testing.assert_array_equal(np.argmax(bins, axis=1), np.floor(np.asarray(coordinate) / 5e-4).astype(int))
    one_sigma_bin = jnp.array([0.02 - width, 0.02 + width])
    centred = kernel_fractions(Kernel.gaussian(width), one_sigma_bin, jnp.array([0.02]), width)
    np.testing.assert_allclose(centred[0, 0], math.erf(1.0 / math.sqrt(2.0)), rtol=1e-12)  # ±1σ holds 68.27 %


@pytest.mark.parametrize("kernel", [Kernel.bin(), Kernel.gaussian(1.2e-3, 0.8e-3)], ids=["bin", "gaussian"])
def test_volume_integral_of_the_volume_fraction_is_the_free_particles_volume(kernel):
    rng = np.random.default_rng(1)
    count = 60
    position = random_positions(rng, count, (0.03, 0.05), (0.01, 0.02))
    radius = rng.uniform(0.7e-3, 1.4e-3, count)
    free = np.arange(count) % 5 != 0
    particles = spheres_from_masses(radius, sphere_mass_kg(radius), ~free)
    grid = ToroidalGrid(QUARTER, (0.02, 0.06), (0.0, 0.03), 40, 30)
    fields = one_snapshot(motion_frame(position, np.zeros_like(position)), particles, grid, kernel)
    total = np.sum(np.asarray(fields.volume_fraction) * grid.volume_m3)
    np.testing.assert_allclose(total, np.sum(4.0 / 3.0 * math.pi * radius[free] ** 3), rtol=1e-10)


# --- contact stress -------------------------------------------------------------------------------


def contact_pair(phi_i_rad: float, radius_i_m: float, radius_j_m: float, overlap_m: float):
    """Two spheres touching with overlap δ at polar angle ≈ φ_i; forces: repulsive f_n and f_t ⊥ n."""
    position_i = at_polar(np.array(0.0405), np.array(phi_i_rad), np.array(0.0151))
    direction = np.array([0.6, 0.48, 0.64])
    direction /= np.linalg.norm(direction)
    position_j = position_i - (radius_i_m + radius_j_m - overlap_m) * direction
    tangential = np.cross(direction, [0.0, 0.0, 1.0])
    tangential *= 0.3e-3 / np.linalg.norm(tangential)
    return np.stack([position_i, position_j]), direction, 2.0e-3, tangential


def expected_contact_stress(position_m, normal, overlap_m, radius_m, force_N) -> list[np.ndarray]:
    """−F ⊗ l in cylindrical components at each particle's own centre, i then j (N m)."""
    contact_point = position_m[0] - (radius_m[0] - 0.5 * overlap_m) * normal
    moments = []
    for centre, force in ((position_m[0], force_N), (position_m[1], -force_N)):
        basis = cylindrical_basis(centre)
        moments.append(-np.outer(basis @ force, basis @ (contact_point - centre)))
    return moments


def pair_frame(position_m, overlap_m, normal_force_N, tangential_force_N) -> Frame:
    return make_frame(
        position_m, np.zeros_like(position_m), np.array([[0, 1]]), np.array([overlap_m]), np.array([normal_force_N]),
        tangential_force_N[None, :], 2,
    )


def test_stress_of_one_contact_is_minus_f_times_l_over_the_bin_volume_for_both_particles():
    radius = np.array([1.1e-3, 0.8e-3])
    overlap = 3e-5
    position, normal, normal_force, tangential = contact_pair(0.6, *radius, overlap)
    particles = all_free(radius)
    frame = pair_frame(position, overlap, normal_force, tangential)
    normal_moments = expected_contact_stress(position, normal, overlap, radius, normal_force * normal)
    tangential_moments = expected_contact_stress(position, normal, overlap, radius, tangential)
    radii = np.hypot(position[:, 0], position[:, 1])
    # both centres in one bin: the bin holds the sum of both halves
    one_bin = ToroidalGrid(QUARTER, (0.035, 0.045), (0.01, 0.02), 1, 1)
    fields = one_snapshot(frame, particles, one_bin, Kernel.bin())
    volume = one_bin.volume_m3[0, 0]
    np.testing.assert_allclose(fields.stress_contact_normal_Pa[0, 0], sum(normal_moments) / volume, rtol=1e-12)
    np.testing.assert_allclose(fields.stress_contact_tangential_Pa[0, 0], sum(tangential_moments) / volume, rtol=1e-12)
    # compression positive: p = f_n |x_i − x_j| / (3V) (f_t ⊥ l adds no trace)
    distance = np.sum(radius) - overlap
    np.testing.assert_allclose(fields.pressure_Pa[0, 0], normal_force * distance / (3 * volume), rtol=1e-12)
    np.testing.assert_allclose(fields.coordination_number[0, 0], 1.0)
    np.testing.assert_allclose(fields.mean_overlap_m[0, 0], overlap)
    np.testing.assert_allclose(fields.mean_normal_force_N[0, 0], normal_force)
    # a radial edge between the centres: each bin holds its own particle's half
    split = 0.5 * (radii[0] + radii[1])
    two_bins = ToroidalGrid(QUARTER, (split - 5e-3, split + 5e-3), (0.01, 0.02), 2, 1)
    fields = one_snapshot(frame, particles, two_bins, Kernel.bin())
    inner, outer = (1, 0) if radii[1] < radii[0] else (0, 1)
    for bin_index, particle in ((0, inner), (1, outer)):
        expected = (normal_moments[particle] + tangential_moments[particle]) / two_bins.volume_m3[bin_index, 0]
        np.testing.assert_allclose(fields.stress_Pa[bin_index, 0], expected, rtol=1e-12)
    without_tangential = one_snapshot(frame, particles, two_bins, Kernel.bin(), include_tangential=False)
    np.testing.assert_allclose(
        without_tangential.stress_Pa[0, 0], normal_moments[inner] / two_bins.volume_m3[0, 0], rtol=1e-12
    )


def test_contact_across_the_periodic_seam_gives_the_fields_of_the_same_contact_inside_the_sector():
    radius = np.array([1.0e-3, 1.2e-3])
    overlap = 4e-5
    grid = ToroidalGrid(QUARTER, (0.035, 0.045), (0.01, 0.02), 10, 10)
    kernel = Kernel.gaussian(1e-3)
    position, normal, normal_force, tangential = contact_pair(0.005, *radius, overlap)  # j lies at φ < 0
    assert math.atan2(position[1, 1], position[1, 0]) < 0.0
    inside = rotate_z(position, 0.3)
    across = position.copy()
    across[1] = rotate_z(position[1], QUARTER)  # j wrapped into the sector, at φ ≈ 90°
    reference_frame = pair_frame(inside, overlap, normal_force, rotate_z(tangential, 0.3))
    reference = one_snapshot(reference_frame, all_free(radius), grid, kernel)
    seam = one_snapshot(pair_frame(across, overlap, normal_force, tangential), all_free(radius), grid, kernel)
    for name in ("stress_contact_normal_Pa", "stress_contact_tangential_Pa", "volume_fraction", "coordination_number"):
        np.testing.assert_allclose(getattr(seam, name), getattr(reference, name), rtol=1e-9, atol=1e-12, err_msg=name)


def test_contact_with_a_fixed_particle_counts_for_the_free_particle_only():
    radius = np.array([1.1e-3, 1.1e-3])
    overlap = 2e-5
    position, normal, normal_force, tangential = contact_pair(0.4, *radius, overlap)
    particles = spheres_from_masses(radius, sphere_mass_kg(radius), np.array([False, True]))
    grid = ToroidalGrid(QUARTER, (0.035, 0.045), (0.01, 0.02), 1, 1)
    fields = one_snapshot(pair_frame(position, overlap, normal_force, tangential), particles, grid, Kernel.bin())
    half = expected_contact_stress(position, normal, overlap, radius, normal_force * normal + tangential)[0]
    volume = grid.volume_m3[0, 0]
    np.testing.assert_allclose(fields.stress_Pa[0, 0], half / volume, rtol=1e-12)
    np.testing.assert_allclose(fields.volume_fraction[0, 0], 4.0 / 3.0 * math.pi * radius[0] ** 3 / volume, rtol=1e-12)


# --- a hydrostatic packing at rest ------------------------------------------------------------------


def hydrostatic_lattice(layers: int, spacing_m: float, radius_m: float, inner_m: float, outer_m: float):
    """A simple cubic lattice (Z + ½)² × layers in the quarter ring, on a fixed bottom layer, at rest.

    The quarter of the lattice (Z + ½)² is mapped onto itself by the 90° rotation, so the
    sector's seam joins it without a defect: site (0, n) touches site (n, 0)'s image. The
    vertical contact under layer k carries the weight of layers k..L−1, (L − k) m g; the
    horizontal contacts in layer k carry m g (L − k − ½), which makes every particle's stress
    isotropic: p = ρ_bulk g (L d − z) with ρ_bulk = m/d³, and no shear.
    """
    mass = sphere_mass_kg(radius_m)
    index = np.arange(int(outer_m / spacing_m) + 1)
    ix, iy = (grid.ravel() for grid in np.meshgrid(index, index, indexing="ij"))
    radius_xy = np.hypot(ix + 0.5, iy + 0.5) * spacing_m
    keep = (radius_xy >= inner_m) & (radius_xy <= outer_m)
    ix, iy = ix[keep], iy[keep]
    per_layer = ix.size
    site = {(int(a), int(b)): n for n, (a, b) in enumerate(zip(ix, iy))}
    in_layer = [(n, site[(a + 1, b)]) for (a, b), n in site.items() if (a + 1, b) in site]
    in_layer += [(n, site[(a, b + 1)]) for (a, b), n in site.items() if (a, b + 1) in site]
    in_layer += [(n, site[(b, 0)]) for (a, b), n in site.items() if a == 0 and (b, 0) in site]
    positions, pairs, forces = [], [], []
    for k in range(-1, layers):  # layer −1: the fixed bottom
        height = np.full(per_layer, (k + 0.5) * spacing_m)
        positions.append(np.stack([(ix + 0.5) * spacing_m, (iy + 0.5) * spacing_m, height], -1))
        offset = (k + 1) * per_layer
        if k >= 0:
            pairs += [(offset + n, offset - per_layer + n) for n in range(per_layer)]
            forces += [(layers - k) * mass * GRAVITY_M_PER_S2] * per_layer
            pairs += [(offset + n, offset + m) for n, m in in_layer]
            forces += [(layers - k - 0.5) * mass * GRAVITY_M_PER_S2] * len(in_layer)
    position = np.concatenate(positions)
    free = np.arange(position.shape[0]) >= per_layer
    return position, np.array(pairs), np.array(forces), free, mass


def test_hydrostatic_packing_at_rest_has_lithostatic_pressure_and_no_shear_stress():
    radius, overlap, layers = 1.0e-3, 2e-5, 12
    spacing = 2.0 * radius - overlap
    inner, outer = 10 * spacing, 26 * spacing
    position, pairs, normal_force, free, mass = hydrostatic_lattice(layers, spacing, radius, inner, outer)
    contacts = len(pairs)
    overlaps, tangential = np.full(contacts, overlap), np.zeros((contacts, 3))
    frame = make_frame(position, np.zeros_like(position), pairs, overlaps, normal_force, tangential)
    count = position.shape[0]
    particles = spheres_from_masses(np.full(count, radius), np.full(count, mass), ~free)
    grid = ToroidalGrid(QUARTER, (inner, outer), (0.0, (layers + 2) * spacing), 16, 14)
    fields = one_snapshot(frame, particles, grid, Kernel.gaussian(spacing))
    r, z = np.meshgrid(grid.radius_m, grid.height_m, indexing="ij")
    interior = (r > inner + 4 * spacing) & (r < outer - 4 * spacing) & (z > 4 * spacing) & (z < (layers - 4) * spacing)
    assert np.sum(interior) >= 8
    bulk_density = mass / spacing**3
    lithostatic = bulk_density * GRAVITY_M_PER_S2 * (layers * spacing - z)
    np.testing.assert_allclose(np.asarray(fields.pressure_Pa)[interior], lithostatic[interior], rtol=1e-4)
    np.testing.assert_allclose(np.asarray(fields.bulk_density_kg_per_m3)[interior], bulk_density, rtol=1e-4)
    np.testing.assert_allclose(
        np.asarray(fields.volume_fraction)[interior], 4.0 / 3.0 * math.pi * radius**3 / spacing**3, rtol=1e-4
    )
    assert np.max(np.asarray(fields.shear_stress_Pa)[interior] / lithostatic[interior]) < 1e-9
    assert np.max(np.asarray(fields.deviatoric_invariant_Pa)[interior] / lithostatic[interior]) < 1e-4
    np.testing.assert_allclose(np.asarray(fields.coordination_number)[interior], 6.0, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(fields.mean_overlap_m)[interior], overlap, rtol=1e-10)
    np.testing.assert_array_equal(np.asarray(fields.stress_kinetic_Pa), 0.0)


# --- velocity, strain rate and kinetic stress --------------------------------------------------------


def scattered_particles(count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return random_positions(rng, count, (0.022, 0.058), (0.001, 0.019)), rng.uniform(0.7e-3, 1.4e-3, count)


@pytest.mark.parametrize("kernel", [Kernel.bin(), Kernel.gaussian(1.5e-3)], ids=["bin", "gaussian"])
def test_rigid_rotation_with_a_uniform_drift_has_no_strain_rate_and_no_kinetic_stress(kernel):
    position, radius = scattered_particles(3000, seed=2)
    rate, drift = 0.3, np.array([0.0, 0.0, -2e-3])
    velocity = rate * np.stack([-position[:, 1], position[:, 0], np.zeros(len(position))], -1) + drift
    grid = ToroidalGrid(QUARTER, (0.02, 0.06), (0.0, 0.02), 10, 5)
    fields = one_snapshot(motion_frame(position, velocity), all_free(radius), grid, kernel)
    assert np.all(np.asarray(fields.strain_rate_valid))
    np.testing.assert_allclose(fields.angular_velocity_rad_per_s, rate, rtol=1e-12)
    assert np.max(np.asarray(fields.strain_rate_per_s)) < 1e-12 * rate
    np.testing.assert_allclose(np.asarray(fields.velocity_m_per_s)[..., 2], drift[2], rtol=1e-12)
    flux_scale = np.max(np.asarray(fields.bulk_density_kg_per_m3)) * (rate * 0.06) ** 2
    assert np.max(np.abs(np.asarray(fields.stress_kinetic_Pa))) < 1e-12 * flux_scale


def band_angular_velocity(radius_m, height_m, rate_rad_per_s=0.2, centre_m=0.045, slope=0.5, width_m=5e-3):
    """ω = Ω/2 (1 + erf(u)), u = (r − R_c(z))/W, R_c = R0 − s z: an error-function band moving in with height."""
    return 0.5 * rate_rad_per_s * (1.0 + jax.scipy.special.erf((radius_m - (centre_m - slope * height_m)) / width_m))


def band_strain_rate_per_s(radius_m, height_m, rate_rad_per_s=0.2, centre_m=0.045, slope=0.5, width_m=5e-3):
    """Eq. 4 for v_φ = ω r: ½ |(r ∂ω/∂r, r ∂ω/∂z)| = (r/2) Ω e^{−u²}/(√π W) √(1 + s²)."""
    u = (radius_m - (centre_m - slope * height_m)) / width_m
    return 0.5 * radius_m * rate_rad_per_s * np.exp(-u * u) / (math.sqrt(math.pi) * width_m) * math.sqrt(1.0 + slope**2)


def band_frame(spacing_m: float = 0.25e-3, seed: int = 3) -> tuple[Frame, Particles]:
    """Points on an (r, z) lattice at random φ with mass ∝ r (uniform density), moving with the band."""
    radius_1d = np.arange(0.02 + 0.5 * spacing_m, 0.06, spacing_m)
    height_1d = np.arange(0.5 * spacing_m, 0.02, spacing_m)
    r, z = (grid.ravel() for grid in np.meshgrid(radius_1d, height_1d, indexing="ij"))
    phi = np.random.default_rng(seed).uniform(0.0, QUARTER, r.size)
    position = at_polar(r, phi, z)
    omega = np.asarray(band_angular_velocity(r, z))
    velocity = omega[:, None] * np.stack([-position[:, 1], position[:, 0], np.zeros(r.size)], -1)
    particles = all_free(np.full(r.size, 5e-4), sphere_mass_kg(5e-4) * r / 0.04)
    return motion_frame(position, velocity), particles


def band_fields(bins_per_cm: int) -> ToroidalFields:
    frame, particles = band_frame()
    grid = ToroidalGrid(QUARTER, (0.02, 0.06), (0.0, 0.02), 4 * bins_per_cm, 2 * bins_per_cm)
    return one_snapshot(frame, particles, grid, Kernel.bin())


def test_error_function_band_gives_the_strain_rate_of_eq4_and_the_error_shrinks_with_resolution():
    errors = []
    for bins_per_cm in (5, 10):
        fields = band_fields(bins_per_cm)
        r, z = np.meshgrid(np.asarray(fields.radius_m), np.asarray(fields.height_m), indexing="ij")
        expected = band_strain_rate_per_s(r, z)
        interior = np.zeros_like(expected, bool)
        interior[1:-1, 1:-1] = True
        error = np.abs(np.asarray(fields.strain_rate_per_s) - expected)[interior]
        errors.append(np.max(error) / np.max(expected))
    band = interior & (expected > 0.2 * np.max(expected))
    np.testing.assert_allclose(np.asarray(fields.shear_plane_angle_rad)[band], math.atan(0.5), atol=0.02)
    assert errors[1] < 0.02
    assert errors[1] < errors[0] / 3.0  # second order: halving the bins divides the error by about 4


def test_kinetic_stress_is_the_mass_weighted_fluctuation_about_the_mean_flow_at_each_particle():
    rng = np.random.default_rng(4)
    count = 7
    position = random_positions(rng, count, (0.036, 0.044), (0.011, 0.019))
    velocity = rng.normal(0.0, 1e-3, (count, 3))
    mass = rng.uniform(1e-6, 3e-6, count)
    grid = ToroidalGrid(QUARTER, (0.035, 0.045), (0.01, 0.02), 1, 1)
    fields = one_snapshot(motion_frame(position, velocity), all_free(np.full(count, 1e-3), mass), grid, Kernel.bin())
    radius = np.hypot(position[:, 0], position[:, 1])
    cylindrical = np.stack([cylindrical_basis(p) @ v for p, v in zip(position, velocity)])
    omega = np.sum(mass * radius * cylindrical[:, 1]) / np.sum(mass * radius**2)
    mean_r, mean_z = (np.sum(mass * cylindrical[:, k]) / np.sum(mass) for k in (0, 2))
    fluctuation = cylindrical - np.stack([np.full(count, mean_r), omega * radius, np.full(count, mean_z)], -1)
    expected = np.einsum("n,na,nb->ab", mass, fluctuation, fluctuation) / grid.volume_m3[0, 0]
    np.testing.assert_allclose(fields.stress_kinetic_Pa[0, 0], expected, rtol=1e-10)
    np.testing.assert_allclose(fields.angular_velocity_rad_per_s[0, 0], omega, rtol=1e-12)
    mean_azimuthal = np.sum(mass * cylindrical[:, 1]) / np.sum(mass)
    np.testing.assert_allclose(fields.velocity_m_per_s[0, 0, 1], mean_azimuthal, rtol=1e-12)


# --- time averaging ---------------------------------------------------------------------------------


def random_contact_frame(seed: int) -> tuple[Frame, Particles]:
    rng = np.random.default_rng(seed)
    position, radius = scattered_particles(200, seed)
    velocity = rng.normal(0.0, 1e-3, position.shape)
    pairs = rng.integers(0, 200, (300, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    rows = len(pairs)
    overlap, normal_force = rng.uniform(-1e-5, 5e-5, rows), rng.normal(1e-3, 5e-4, rows)
    frame = make_frame(position, velocity, pairs, overlap, normal_force, rng.normal(0.0, 1e-4, (rows, 3)), 320)
    return frame, all_free(radius)


def test_identical_snapshots_give_the_fields_of_one_and_streamed_sums_match_the_series():
    frame, particles = random_contact_frame(5)
    other, _ = random_contact_frame(6)
    grid = ToroidalGrid(QUARTER, (0.02, 0.06), (0.0, 0.02), 8, 4)
    kernel = Kernel.gaussian(2e-3)
    single = frame_sums(frame, particles, grid, kernel, SPACE)
    one = fields_from_sums(single, grid, kernel)
    many = coarse_grain(stack_frames([frame] * 3), particles, grid, kernel, SPACE)
    np.testing.assert_array_equal(many.snapshot_count, 3.0)
    for name in ToroidalFields.__dataclass_fields__:
        if name != "snapshot_count":
            np.testing.assert_allclose(getattr(many, name), getattr(one, name), rtol=1e-11, atol=1e-14, err_msg=name)
    streamed = combine(combine(single, frame_sums(other, particles, grid, kernel, SPACE)), single)
    series = series_sums(stack_frames([frame, other, frame]), particles, grid, kernel, SPACE)
    for leaf_streamed, leaf_series in zip(jax.tree.leaves(streamed), jax.tree.leaves(series), strict=True):
        np.testing.assert_allclose(leaf_streamed, leaf_series, rtol=1e-12, atol=1e-30)


def test_kinetic_stress_of_a_window_includes_the_fluctuations_between_snapshots():
    position, radius = scattered_particles(50, seed=7)
    velocity = np.random.default_rng(7).normal(0.0, 1e-3, position.shape)
    grid = ToroidalGrid(QUARTER, (0.02, 0.06), (0.0, 0.02), 2, 1)
    particles = all_free(radius)
    frames = stack_frames([motion_frame(position, velocity), motion_frame(position, -velocity)])
    fields = coarse_grain(frames, particles, grid, Kernel.bin(), SPACE)
    np.testing.assert_allclose(fields.velocity_m_per_s, 0.0, atol=1e-18)
    cylindrical = np.stack([cylindrical_basis(p) @ v for p, v in zip(position, velocity)])
    mass = np.asarray(particles.mass_kg)
    in_inner = np.hypot(position[:, 0], position[:, 1]) < 0.04
    inner_velocity = cylindrical[in_inner]
    expected = np.einsum("n,na,nb->ab", mass[in_inner], inner_velocity, inner_velocity) / grid.volume_m3[0, 0]
    np.testing.assert_allclose(fields.stress_kinetic_Pa[0, 0], expected, rtol=1e-10)


# --- walls ------------------------------------------------------------------------------------------


def test_wall_correction_keeps_a_uniform_material_uniform_up_to_the_walls_but_not_at_the_free_surface():
    spacing, width = 0.25e-3, 1e-3
    inner, outer, surface = 0.02, 0.03, 0.012
    r, z = (grid.ravel() for grid in np.meshgrid(np.arange(inner + 0.5 * spacing, outer, spacing),
                                                  np.arange(0.5 * spacing, surface, spacing), indexing="ij"))
    position = at_polar(r, np.random.default_rng(8).uniform(0.0, QUARTER, r.size), z)
    radius = 5e-5 * (r / inner) ** (1.0 / 3.0)  # volume ∝ r: uniform density in the ring
    expected = 4.0 / 3.0 * math.pi * (5e-5) ** 3 / (inner * spacing * spacing * QUARTER)
    grid = ToroidalGrid(QUARTER, (inner, outer), (0.0, surface), 10, 12)
    bounds = CellBounds(inner, outer, 0.0)
    frame, particles = motion_frame(position, np.zeros_like(position)), all_free(radius)
    corrected = one_snapshot(frame, particles, grid, Kernel.gaussian(width), bounds=bounds)
    plain = one_snapshot(frame, particles, grid, Kernel.gaussian(width))
    below_surface = np.asarray(grid.height_m) < surface - 3 * width
    np.testing.assert_allclose(np.asarray(corrected.volume_fraction)[:, below_surface], expected, rtol=5e-3)
    assert np.all(np.asarray(plain.volume_fraction)[[0, -1], :][:, below_surface] < 0.75 * expected)
    assert np.all(np.asarray(plain.volume_fraction)[:, 0] < 0.75 * expected)
    assert np.all(np.asarray(corrected.volume_fraction)[:, -1] < 0.75 * expected)  # the free surface stays smeared


def test_bin_kernel_normalises_a_bin_partly_outside_the_cell_by_its_volume_inside():
    inner, outer = 0.0203, 0.0297
    grid = ToroidalGrid(QUARTER, (0.02, 0.03), (-0.001, 0.004), 10, 5)
    fraction = np.asarray(inside_fraction(grid, Kernel.bin(), CellBounds(inner, outer, 0.0, 0.0035)))
    edges_r, edges_z = grid.radial_edges_m, grid.height_edges_m
    low, high = np.clip(edges_r[:-1], inner, outer), np.clip(edges_r[1:], inner, outer)
    radial = (high**2 - low**2) / (edges_r[1:] ** 2 - edges_r[:-1] ** 2)
    vertical = (np.clip(edges_z[1:], 0.0, 0.0035) - np.clip(edges_z[:-1], 0.0, 0.0035)) / grid.height_spacing_m
    np.testing.assert_allclose(fraction, radial[:, None] * vertical[None, :], rtol=1e-10, atol=1e-15)


# --- stress invariants ------------------------------------------------------------------------------


def test_simple_shear_coaxial_stress_has_equal_shear_stress_and_deviatoric_invariants():
    pressure, shear, angle = 300.0, 45.0, 0.7
    gradient = np.array([math.cos(angle), 0.0, math.sin(angle)])
    azimuthal = np.array([0.0, 1.0, 0.0])
    stress = pressure * np.eye(3) + shear * (np.outer(azimuthal, gradient) + np.outer(gradient, azimuthal))
    invariants = stress_invariants(jnp.asarray(stress))
    np.testing.assert_allclose(invariants.pressure_Pa, pressure, rtol=1e-12)
    for value in (invariants.shear_stress_Pa, invariants.deviatoric_stress_Pa, invariants.deviatoric_invariant_Pa):
        np.testing.assert_allclose(value, shear, rtol=1e-12)


def test_stress_invariants_of_a_general_tensor_follow_their_definitions():
    rng = np.random.default_rng(9)
    stress = rng.normal(100.0, 30.0, (5, 3, 3))
    invariants = stress_invariants(jnp.asarray(stress))
    symmetric = 0.5 * (stress + np.swapaxes(stress, 1, 2))
    eigenvalues = np.linalg.eigvalsh(symmetric)
    differences = (eigenvalues[:, 0] - eigenvalues[:, 1]) ** 2 + (eigenvalues[:, 1] - eigenvalues[:, 2]) ** 2
    differences += (eigenvalues[:, 2] - eigenvalues[:, 0]) ** 2
    np.testing.assert_allclose(invariants.pressure_Pa, np.trace(stress, axis1=1, axis2=2) / 3.0, rtol=1e-12)
    np.testing.assert_allclose(invariants.shear_stress_Pa, np.hypot(symmetric[:, 0, 1], symmetric[:, 2, 1]), rtol=1e-12)
    half_range = 0.5 * (eigenvalues[:, 2] - eigenvalues[:, 0])
    np.testing.assert_allclose(invariants.deviatoric_stress_Pa, half_range, rtol=1e-12)
    np.testing.assert_allclose(invariants.deviatoric_invariant_Pa, np.sqrt(differences / 6.0), rtol=1e-12)  # sqrt(J2)


# --- differentiability -------------------------------------------------------------------------------


def test_fields_are_differentiable_in_forces_positions_and_kernel_width():
    frame, particles = random_contact_frame(10)
    grid = ToroidalGrid(QUARTER, (0.02, 0.06), (0.0, 0.02), 8, 4)

    @jax.jit
    def mean_pressure(forces: jax.Array, position: jax.Array, width: jax.Array) -> jax.Array:
        changed = Frame(position, frame.velocity_m_per_s, replace(frame.contacts, normal_force_N=forces))
        kernel = Kernel.gaussian(width)
        return jnp.mean(fields_from_sums(frame_sums(changed, particles, grid, kernel, SPACE), grid, kernel).pressure_Pa)

    forces, position, width = frame.contacts.normal_force_N, frame.position_m, jnp.asarray(2e-3)
    by_force, by_position, by_width = jax.grad(mean_pressure, argnums=(0, 1, 2))(forces, position, width)
    assert np.all(np.isfinite(by_position)) and np.any(by_position != 0.0)
    # the contact pressure is linear in the normal forces (the kinetic part does not depend on them)
    linear_part = mean_pressure(forces, position, width) - mean_pressure(jnp.zeros_like(forces), position, width)
    np.testing.assert_allclose(jnp.vdot(by_force, forces), linear_part, rtol=1e-10)
    step = 1e-7
    above, below = mean_pressure(forces, position, width + step), mean_pressure(forces, position, width - step)
    numeric = (above - below) / (2 * step)
    np.testing.assert_allclose(by_width, numeric, rtol=1e-5)
