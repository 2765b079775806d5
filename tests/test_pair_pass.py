"""The native pair and wall passes (`jdem.simulate.pair_pass`, `jdem/simulate/native/pair_pass.cc`) against the JAX references.

- one pass: 12,000 particles in pairs near contact (wrapped across the periodic faces of a box and a
  30° sector, and in free space), one slot each, 4,000 further slots between random particles (so
  that forces add up over several slots per particle) and 2,000 empty slots; the slots cover every
  branch of the normal law (no contact, loading, un/reloading, limit, adhesive), sliding and
  sticking, zero separations and zero springs; for Luding's law, a cohesionless one with high
  friction and the linear law (Coulomb limit on |f_n|): every output, per slot and per particle,
  agrees to round-off (float64: 1e-12 of the output's largest value; float32: 1e-4), the branch
  codes exactly; the slots are split over threads, and two calls agree bitwise;
- the walls pass: 12,000 particles against four walls (a split bottom moving beyond a radius, a
  rotating outer and a resting inner cylinder, a tilted lid; distances from overlapping to apart,
  spins, histories for every wall, a tenth of the particles fixed), for the same three laws and both
  precisions: every output, per particle and summed over the particles, agrees to the same
  round-off, untouched histories are reset exactly; with no contact the sums are zero and the
  largest overlap is the reference's;
- under `vmap` over laws (one call for all members) it matches the reference member by member; members
  whose lists differ in length are each split over the threads by their own list (the same bits as alone);
- derivatives are the reference's: `jax.jvp` and `jax.grad` through the native paths (pairs and
  walls, the latter also with respect to the positions) equal those of the references;
- the tangent passes: `jacfwd` with three tangents (kc, μ and a shift of the positions) takes the
  native tangent pass (one of two tangents and one of one) and equals the reference's Jacobian of every
  output to 1e-11 of its largest derivative, for every space and law and for the walls; under `vmap`
  over laws (batched primals) member by member; in float32 the derivatives are the reference's;
- the engine: the 200-sphere scene of tests/test_engine_reference.py (compressed, with random
  velocities, adhesion and a wall), 1,000 steps with `contact_implementation="native"` and `"jax"`:
  positions agree to 1e-12 of the box width, the contacts are the same;
- without the kernel (`JDEM_NATIVE_KERNEL=0`, or no compiler) the reference runs, with a warning
  when the build fails.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from engine_helpers import COMPRESSED_BOX_WIDTH_M, COMPRESSED_PERIODIC, compressed_box_scene, run_chunks
from jdem.contact.history import ContactHistory, NormalBranch
from jdem.contact.law import linear_law, luding_law
from jdem.simulate.native_library import kernel_targets
from jdem.simulate.pair_pass import SlotRecord, pair_pass, reference_pair_pass, reference_walls_pass, walls_pass
from jdem.simulate.space import FreeSpace, PeriodicBox, PeriodicSector
from jdem.simulate.walls import CylinderWall, PlaneWall

PAIR_COUNT = 6_000  # particles 2k and 2k + 1 near contact, one slot each
EXTRA_SLOTS = 4_000  # random further pairs (mostly apart): several slots per particle to add up
EMPTY_SLOTS = 2_000  # sentinel slots at the end
TIME_STEP_S = 1e-5
LAWS = {
    "luding": luding_law(),
    "cohesionless, mu 0.5": luding_law(adhesive_over_elastic=0.0, friction_coefficient=0.5),
    "linear, absolute normal": linear_law(1e3, 300.0, 0.01, 0.003, 0.4),
}
SPACES = {
    "free": FreeSpace((0.0, 0.0, 0.0), (0.02, 0.02, 0.02)),
    "periodic box": PeriodicBox((0.0, 0.0, 0.0), (0.02, 0.02, 0.02), (True, True, False)),
    "periodic sector": PeriodicSector(math.pi / 6.0, 0.01, 0.03, 0.0, 0.02),
}
SLOT_FIELDS = ("overlap_m", "normal_force_N", "tangential_force_N", "branch")
PARTICLE_FIELDS = ("force_N", "torque_Nm")


@dataclasses.dataclass(frozen=True)
class Scene:
    """Particles and pair slots for one call of the pair pass."""

    radius_m: jax.Array
    position_m: jax.Array
    velocity_m_per_s: jax.Array
    angular_velocity_rad_per_s: jax.Array
    pairs: jax.Array
    history: ContactHistory

    def arguments(self) -> tuple:
        return (self.radius_m, self.position_m, self.velocity_m_per_s, self.angular_velocity_rad_per_s, self.pairs, self.history)


def random_scene(space, seed: int, dtype=jnp.float64, pair_count: int = PAIR_COUNT) -> Scene:
    """Particle 2k + 1 at 0.9-1.02 contact distances from 2k, in a random direction, wrapped into the
    cell (so that many slots reach across its periodic faces); 0.1 % at zero separation; random
    velocities, spins and histories (the first slots without a spring)."""
    rng = np.random.default_rng(seed)
    count = 2 * pair_count
    radius = rng.uniform(0.5e-3, 1e-3, count)
    if isinstance(space, PeriodicSector):
        r, phi = rng.uniform(0.012, 0.028, pair_count), rng.uniform(0.0, space.angle_rad, pair_count)
        first = np.stack([r * np.cos(phi), r * np.sin(phi), rng.uniform(0.002, 0.018, pair_count)], axis=1)
    else:
        first = rng.uniform(0.0, 0.02, (pair_count, 3))
    direction = rng.normal(size=(pair_count, 3))
    distance = (radius[0::2] + radius[1::2]) * rng.uniform(0.9, 1.02, pair_count)
    distance[: pair_count // 1000] = 0.0
    second = first + direction / np.linalg.norm(direction, axis=1)[:, None] * distance[:, None]
    second = np.asarray(space.wrap(jnp.asarray(second))[0])
    position = np.empty((count, 3))
    position[0::2], position[1::2] = first, second
    near = np.stack([np.arange(0, count, 2), np.arange(1, count, 2)], axis=1)
    extra = np.sort(rng.choice(count, size=(EXTRA_SLOTS, 2)), axis=1)
    extra = extra[extra[:, 0] != extra[:, 1]]
    pairs = np.concatenate([near, extra, np.full((EMPTY_SLOTS, 2), count)]).astype(np.int32)
    slots = pairs.shape[0]
    spring = rng.normal(size=(slots, 3)) * 1e-5
    spring[:100] = 0.0
    as_array = lambda value: jnp.asarray(value, dtype)  # noqa: E731
    return Scene(
        radius_m=as_array(radius),
        position_m=as_array(position),
        velocity_m_per_s=as_array(rng.normal(size=(count, 3)) * 0.01),
        angular_velocity_rad_per_s=as_array(rng.normal(size=(count, 3)) * 10.0),
        pairs=jnp.asarray(pairs),
        history=ContactHistory(as_array(rng.uniform(0.0, 3e-5, slots)), as_array(spring)),
    )


def outputs(result) -> dict[str, np.ndarray]:
    values = {name: np.asarray(getattr(result.record, name)) for name in SLOT_FIELDS}
    values.update({name: np.asarray(getattr(result, name)) for name in PARTICLE_FIELDS})
    values["largest_overlap_m"] = np.asarray(result.largest_overlap_m)
    values["max_overlap_m"] = np.asarray(result.history.max_overlap_m)
    values["tangential_spring_m"] = np.asarray(result.history.tangential_spring_m)
    return values


def assert_close(native: dict, reference: dict, tolerance: float, where: str = "") -> None:
    """Every output within `tolerance` of the reference's largest |value|; the branch codes, where given, exactly."""
    if "branch" in reference:
        np.testing.assert_array_equal(native["branch"], reference["branch"])
    for field, value in reference.items():
        assert native[field].dtype == value.dtype, field
        error, scale = np.max(np.abs(native[field] - value)), np.max(np.abs(value))
        assert error <= tolerance * scale, f"{where}{field}: {error:.3g} against {tolerance * scale:.3g}"


def assert_derivatives_agree(native_loss, reference_loss, primals: tuple, tangents: tuple) -> None:
    """`jax.jvp` and `jax.grad` (all arguments) of the native path's loss equal the reference's, and are finite."""
    native_value, native_tangent = jax.jit(lambda *a: jax.jvp(native_loss, a, tangents))(*primals)
    jax_value, jax_tangent = jax.jit(lambda *a: jax.jvp(reference_loss, a, tangents))(*primals)
    np.testing.assert_allclose(native_value, jax_value, rtol=1e-13)
    np.testing.assert_allclose(native_tangent, jax_tangent, rtol=1e-12)
    argnums = tuple(range(len(primals)))
    native_gradient = jax.jit(jax.grad(native_loss, argnums=argnums))(*primals)
    jax_gradient = jax.jit(jax.grad(reference_loss, argnums=argnums))(*primals)
    for native, reference in zip(native_gradient, jax_gradient):
        assert np.all(np.isfinite(native))
        np.testing.assert_allclose(native, reference, rtol=1e-12, atol=1e-12 * np.max(np.abs(reference)))


@functools.lru_cache(maxsize=None)
def passes(space):
    native = jax.jit(lambda law, *arguments: pair_pass(space, law, *arguments, TIME_STEP_S))
    reference = jax.jit(lambda law, *arguments: reference_pair_pass(space, law, *arguments, TIME_STEP_S))
    return native, reference


def test_the_kernels_build_here():
    assert kernel_targets() is not None, (
        "the native contact kernels did not build: they need a C++ compiler ($CXX, default c++); see the warning logged above"
    )


@pytest.mark.parametrize("dtype, tolerance", [(jnp.float64, 1e-12), (jnp.float32, 1e-4)], ids=["float64", "float32"])
@pytest.mark.parametrize("law_name", list(LAWS))
@pytest.mark.parametrize("space_name", list(SPACES))
def test_kernel_matches_the_reference(space_name, law_name, dtype, tolerance):
    space, law = SPACES[space_name], LAWS[law_name]
    scene = random_scene(space, seed=2, dtype=dtype)
    native_pass, reference_pass = passes(space)
    native, reference = outputs(native_pass(law, *scene.arguments())), outputs(reference_pass(law, *scene.arguments()))
    branches = np.bincount(reference["branch"], minlength=5)
    if law_name.startswith("linear"):
        assert branches[NormalBranch.LIMIT] > 1000 and branches[NormalBranch.NO_CONTACT] > 1000
    else:  # every branch of Luding's law is exercised
        assert np.all(branches > 100), branches
    touching = reference["overlap_m"] > 0
    limit = np.asarray(law.tangential.friction_coefficient) * np.abs(reference["normal_force_N"])
    sliding = np.linalg.norm(reference["tangential_force_N"], axis=1) >= 0.999 * limit
    assert 0 < np.sum(sliding & touching) < np.sum(touching)  # sliding and sticking contacts
    assert_close(native, reference, tolerance)
    again = outputs(native_pass(law, *scene.arguments()))
    for field, value in native.items():
        np.testing.assert_array_equal(again[field], value)  # the threads' split does not change a bit


WALL_PARTICLES = 12_000
WALLS = (  # a split bottom, a rotating outer and a resting inner cylinder, a tilted lid
    PlaneWall(point_m=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), rotation_rad_per_s=0.5, rotating_beyond_radius_m=0.02),
    CylinderWall(radius_m=0.03, particles_inside=True, rotation_rad_per_s=0.5),
    CylinderWall(radius_m=0.01, particles_inside=False),
    PlaneWall(point_m=(0.0, 0.0, 0.02), normal=tuple(np.array([0.1, -0.2, -1.0]) / np.linalg.norm([0.1, -0.2, -1.0]))),
)


def random_walls_scene(seed: int, dtype=jnp.float64, count: int = WALL_PARTICLES) -> tuple:
    """The walls pass's arguments (but the walls and dt): radii 0.5-1 mm in the annulus 10 mm < r < 30 mm,
    0 < z < 20 mm of `WALLS`, a fifth of the particles each with its centre 0.5-1.3 radii from one wall (most
    of them touching it; those at the bottom on both sides of the split radius, some in the corners with a
    cylinder), the last fifth inside, apart from all; random velocities, spins and histories for every wall
    (the untouched too, so that their reset shows), one particle in ten fixed."""
    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.5e-3, 1e-3, count)
    gap = radius * rng.uniform(0.5, 1.3, count)
    axis_distance = rng.uniform(0.0115, 0.0285, count)
    height = rng.uniform(0.0015, 0.0185, count)
    group = np.arange(count) % 5
    height = np.where(group == 0, gap, height)
    axis_distance = np.where(group == 1, 0.03 - gap, np.where(group == 2, 0.01 + gap, axis_distance))
    angle = rng.uniform(0.0, 2.0 * np.pi, count)
    position = np.stack([axis_distance * np.cos(angle), axis_distance * np.sin(angle), height], axis=1)
    lid = WALLS[3]
    lid_normal = np.asarray(lid.normal)
    lid_distance = (position - np.asarray(lid.point_m)) @ lid_normal
    position = np.where((group == 3)[:, None], position + (gap - lid_distance)[:, None] * lid_normal, position)
    as_array = lambda value: jnp.asarray(value, dtype)  # noqa: E731
    history = tuple(
        ContactHistory(as_array(rng.uniform(0.0, 3e-5, count)), as_array(rng.normal(size=(count, 3)) * 1e-5 * (rng.uniform(size=(count, 1)) < 0.8)))
        for _ in WALLS
    )
    return (
        as_array(radius),
        as_array(position),
        as_array(rng.normal(size=(count, 3)) * 0.01),
        as_array(rng.normal(size=(count, 3)) * 10.0),
        jnp.asarray(rng.uniform(size=count) > 0.1),
        history,
    )


def walls_outputs_of(result) -> dict[str, jax.Array]:
    fields = {name: getattr(result, name) for name in (
        "force_N", "torque_Nm", "force_by_wall_N", "moving_moment_Nm", "resting_moment_Nm", "largest_overlap_m")}
    for wall, history in enumerate(result.history):
        fields[f"max_overlap_m {wall}"] = history.max_overlap_m
        fields[f"tangential_spring_m {wall}"] = history.tangential_spring_m
    return fields


def walls_outputs(result) -> dict[str, np.ndarray]:
    return {name: np.asarray(value) for name, value in walls_outputs_of(result).items()}


native_walls_pass = jax.jit(lambda law, *arguments: walls_pass(WALLS, law, *arguments, TIME_STEP_S))
jax_walls_pass = jax.jit(lambda law, *arguments: reference_walls_pass(WALLS, law, *arguments, TIME_STEP_S))


@pytest.mark.parametrize("implementation", ["native", "jax"])
def test_a_pass_that_does_not_record_keeps_the_given_record_and_reports_its_largest_overlap(implementation):
    """record=False: the slot record comes back as given, bit for bit (the kernel writes it in place only when
    recording), while forces, history and the largest overlap are this pass's; record=True writes this pass's."""
    space, law = SPACES["periodic sector"], LAWS["luding"]
    scene = random_scene(space, seed=5)
    slots = scene.pairs.shape[0]
    given = SlotRecord(
        overlap_m=jnp.linspace(-1.0, 1.0, slots), normal_force_N=jnp.full((slots,), 7.0),
        tangential_force_N=jnp.full((slots, 3), -3.0), branch=jnp.full((slots,), 2, jnp.int8),
    )
    run = jax.jit(lambda record: pair_pass(space, law, *scene.arguments(), TIME_STEP_S, implementation, record, given))
    kept, written = run(False), run(True)
    reference = reference_pair_pass(space, law, *scene.arguments(), TIME_STEP_S)
    for name in SLOT_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(kept.record, name)), np.asarray(getattr(given, name)))
        expected = np.asarray(getattr(reference.record, name))
        np.testing.assert_allclose(np.asarray(getattr(written.record, name)), expected, rtol=0, atol=1e-12 * np.max(np.abs(expected)))
    np.testing.assert_array_equal(np.asarray(kept.force_N), np.asarray(written.force_N))
    np.testing.assert_array_equal(np.asarray(kept.history.tangential_spring_m), np.asarray(written.history.tangential_spring_m))
    largest = float(np.max(np.asarray(reference.record.overlap_m)))
    assert largest > 0.0
    assert float(kept.largest_overlap_m) == pytest.approx(largest, rel=1e-12)
    assert float(written.largest_overlap_m) == float(kept.largest_overlap_m)
    empty = SlotRecord.empty(slots, jnp.float64)
    no_contact = pair_pass(space, law, *scene.arguments()[:4], jnp.full_like(scene.pairs, scene.radius_m.shape[0]),
                           scene.history, TIME_STEP_S, implementation, True, empty)
    assert float(no_contact.largest_overlap_m) == -1.0


@pytest.mark.parametrize("dtype, tolerance", [(jnp.float64, 1e-12), (jnp.float32, 3e-4)], ids=["float64", "float32"])
@pytest.mark.parametrize("law_name", list(LAWS))
def test_walls_kernel_matches_the_reference(law_name, dtype, tolerance):
    """Every output of the walls kernel, per particle and summed, agrees with the JAX composition to round-off,
    for a scene that touches each of four walls (two planes, one of them split into a moving and a resting part,
    and two cylinders); two calls agree bitwise. (float32: the kernel takes each wall's normal from the
    positions, as the reference does, but with other roundings; the torque (a − δ/2) n × F of a contact whose
    force lies almost along n cancels, and n's error of 10⁻⁷ times |F| comes to 1.1·10⁻⁴ of the largest torque.
    Every other output agrees to 10⁻⁵.)"""
    law, arguments = LAWS[law_name], random_walls_scene(seed=7, dtype=dtype)
    native, reference = walls_outputs(native_walls_pass(law, *arguments)), walls_outputs(jax_walls_pass(law, *arguments))
    radius, position, _, _, active, history = (np.asarray(value) if not isinstance(value, tuple) else value for value in arguments)
    for wall_index, wall in enumerate(WALLS):
        distance = np.asarray(wall.contact(jnp.asarray(position))[0])
        touching = active & (radius - distance > 0.0)
        assert 0.1 * WALL_PARTICLES < np.sum(touching) < 0.3 * WALL_PARTICLES, wall_index
        untouched = ~touching & (np.asarray(history[wall_index].max_overlap_m) > 0.0)
        assert np.sum(untouched) > 0.5 * WALL_PARTICLES  # histories to reset
        np.testing.assert_array_equal(native[f"max_overlap_m {wall_index}"][untouched], 0.0)
        np.testing.assert_array_equal(native[f"tangential_spring_m {wall_index}"][untouched], 0.0)
    assert np.all(reference["force_N"][~active] == 0.0) and np.all(np.abs(reference["force_by_wall_N"]) > 0.0)
    assert reference["moving_moment_Nm"] != 0.0 and reference["resting_moment_Nm"] != 0.0
    assert reference["largest_overlap_m"] > 0.0
    assert_close(native, reference, tolerance)
    again = walls_outputs(native_walls_pass(law, *arguments))
    for field, value in native.items():
        np.testing.assert_array_equal(again[field], value, err_msg=field)


def test_walls_kernel_with_no_contact_gives_zero_sums_and_reset_histories():
    """Particles all clear of the walls: no force, zero sums (the largest overlap 0), reset histories, as the
    reference gives; and the same with every particle fixed where they touch."""
    law = LAWS["luding"]
    radius, position, velocity, spin, active, history = random_walls_scene(seed=11, count=500)
    position = position.at[:, 2].set(0.01)
    position = position.at[:, :2].multiply((0.02 / jnp.linalg.norm(position[:, :2], axis=1))[:, None])
    arguments = (radius, position, velocity, spin, active, history)
    native, reference = walls_outputs(native_walls_pass(law, *arguments)), walls_outputs(jax_walls_pass(law, *arguments))
    for field, value in reference.items():
        np.testing.assert_array_equal(native[field], value, err_msg=field)
    assert np.all(native["force_N"] == 0.0) and native["moving_moment_Nm"] == 0.0 and native["largest_overlap_m"] == 0.0
    assert np.all(native["max_overlap_m 0"] == 0.0) and np.any(np.asarray(history[0].max_overlap_m) > 0.0)
    touching = random_walls_scene(seed=11, count=500)
    all_fixed = (*touching[:4], jnp.zeros_like(active), touching[5])
    native, reference = walls_outputs(native_walls_pass(law, *all_fixed)), walls_outputs(jax_walls_pass(law, *all_fixed))
    for field, value in reference.items():
        np.testing.assert_array_equal(native[field], value, err_msg=field)
    assert np.all(native["force_N"] == 0.0) and native["largest_overlap_m"] == 0.0


def test_without_walls_the_pass_gives_nothing():
    law = LAWS["luding"]
    radius, position, velocity, spin, active, _ = random_walls_scene(seed=12, count=100)
    for implementation in ("native", "jax"):
        result = walls_pass((), law, radius, position, velocity, spin, active, (), TIME_STEP_S, implementation)
        assert result.history == () and result.force_by_wall_N.shape == (0, 3)
        assert np.all(np.asarray(result.force_N) == 0.0) and float(result.largest_overlap_m) == 0.0


def test_walls_kernel_under_vmap_matches_each_member():
    laws = [luding_law(adhesive_over_elastic=kc, friction_coefficient=mu) for kc, mu in ((0.0, 0.01), (0.2, 0.3), (1.0, 0.5))]
    stacked = jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(leaf) for leaf in leaves]), *laws)
    arguments = random_walls_scene(seed=8, count=3000)
    batched = jax.jit(jax.vmap(lambda law: walls_pass(WALLS, law, *arguments, TIME_STEP_S)))(stacked)
    for member, law in enumerate(laws):
        member_result = jax.tree.map(lambda leaf: leaf[member], batched)
        assert_close(walls_outputs(member_result), walls_outputs(jax_walls_pass(law, *arguments)), 1e-12, f"member {member}: ")


def test_walls_derivatives_are_the_references():
    """With respect to the law's parameters, the positions and the velocities; against the split bottom and the
    rotating cylinder (the other two walls' derivatives are of the same code)."""
    law, arguments, walls = luding_law(), random_walls_scene(seed=9, count=500), WALLS[:2]

    def loss(implementation):
        def of(kc, mu, position, velocity):
            result = implementation(
                walls, law.with_adhesion_and_friction(kc, mu), arguments[0], position, velocity, arguments[3],
                arguments[4], arguments[5][:2], TIME_STEP_S,
            )
            return (
                jnp.sum(result.force_N**2) + jnp.sum(result.torque_Nm) * 1e3 + result.moving_moment_Nm * 1e2
                + sum(jnp.sum(history.tangential_spring_m) for history in result.history)
            )

        return of

    primals = (jnp.asarray(100.0), jnp.asarray(0.2), arguments[1], arguments[2])
    tangents = (jnp.asarray(1.0), jnp.asarray(0.5), jnp.ones_like(arguments[1]) * 1e-6, jnp.ones_like(arguments[2]) * 1e-3)
    assert_derivatives_agree(loss(walls_pass), loss(reference_walls_pass), primals, tangents)


def test_slots_across_periodic_faces_see_the_nearest_image():
    space = SPACES["periodic sector"]
    scene = random_scene(space, seed=3)
    _, reference_pass = passes(space)
    overlap = np.asarray(reference_pass(LAWS["luding"], *scene.arguments()).record.overlap_m)[:PAIR_COUNT]
    first = np.asarray(scene.position_m)[0::2]
    second = np.asarray(scene.position_m)[1::2]
    apart_in_the_cell = np.linalg.norm(first - second, axis=1) > 0.005
    assert np.sum(apart_in_the_cell) > 100  # wrapped across φ = 0 or φ = Φ
    assert np.all(overlap[apart_in_the_cell] > -0.1 * 2e-3)  # yet near contact through the image


def test_kernel_under_vmap_matches_each_member():
    laws = [luding_law(adhesive_over_elastic=kc, friction_coefficient=mu) for kc, mu in ((0.0, 0.01), (0.2, 0.3), (1.0, 0.5))]
    stacked = jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(leaf) for leaf in leaves]), *laws)
    space = SPACES["periodic box"]
    scene = random_scene(space, seed=4, pair_count=1500)
    batched = jax.jit(jax.vmap(lambda law: pair_pass(space, law, *scene.arguments(), TIME_STEP_S)))(stacked)
    _, reference_pass = passes(space)
    for member, law in enumerate(laws):
        member_result = jax.tree.map(lambda leaf: leaf[member], batched)
        assert_close(outputs(member_result), outputs(reference_pass(law, *scene.arguments())), 1e-12, f"member {member}: ")


def test_each_member_is_split_over_the_threads_by_its_own_list():
    """The kernel cuts a member's used slots (up to its last active one) into 1, 2 or 4 parts, one accumulator
    each. Members whose lists are 300 slots (100 pairs, each in three slots in a row, whose forces add), 5,000
    (with empty slots among the used ones) and about 10,000 slots long (one, two and four parts) give under
    `vmap` the bits of their own calls, whatever the members beside them (so a batch split over devices is the
    same bits), and the reference's results. (Split as the longest member's, the first would differ.)"""
    space, law = SPACES["periodic box"], luding_law()
    scene = random_scene(space, seed=5)
    count, slots = scene.radius_m.shape[0], scene.pairs.shape[0]  # slots: the last EMPTY_SLOTS are sentinels
    sentinel = np.full(2, count, np.int32)
    short, middle = np.array(scene.pairs), np.array(scene.pairs)
    short[:300] = np.repeat(short[:100], 3, axis=0)  # each pair thrice, with three histories: its forces add
    short[300:] = sentinel
    middle[5_000:] = sentinel
    middle[1_000:1_700] = sentinel  # a hole: slots the parts' edges fall into are empty and idle
    member_pairs = [jnp.asarray(short), jnp.asarray(middle), scene.pairs]
    assert slots - EMPTY_SLOTS > 4 * 2048  # four parts
    single = jax.jit(lambda pairs: pair_pass(space, law, scene.radius_m, scene.position_m, scene.velocity_m_per_s,
                                             scene.angular_velocity_rad_per_s, pairs, scene.history, TIME_STEP_S))
    batched = jax.jit(jax.vmap(single))(jnp.stack(member_pairs))
    _, reference_pass = passes(space)
    for member, pairs in enumerate(member_pairs):
        member_result = outputs(jax.tree.map(lambda leaf: leaf[member], batched))
        own = outputs(single(pairs))
        for field, value in own.items():
            np.testing.assert_array_equal(member_result[field], value, err_msg=f"member {member}: {field}")
        arguments = (scene.radius_m, scene.position_m, scene.velocity_m_per_s, scene.angular_velocity_rad_per_s, pairs, scene.history)
        assert_close(own, outputs(reference_pass(law, *arguments)), 1e-12, f"member {member}: ")


def test_derivatives_are_the_references():
    space, law = SPACES["periodic sector"], luding_law()
    scene = random_scene(space, seed=6, pair_count=1000)

    def loss(implementation):
        def of(kc, mu, position):
            arguments = (scene.radius_m, position, *scene.arguments()[2:])
            result = implementation(space, law.with_adhesion_and_friction(kc, mu), *arguments, TIME_STEP_S)
            return jnp.sum(result.force_N**2) + jnp.sum(result.torque_Nm) * 1e3 + jnp.sum(result.history.tangential_spring_m)

        return of

    primals = (jnp.asarray(100.0), jnp.asarray(0.2), scene.position_m)
    tangents = (jnp.asarray(1.0), jnp.asarray(0.5), jnp.ones_like(scene.position_m) * 1e-6)
    assert_derivatives_agree(loss(pair_pass), loss(reference_pair_pass), primals, tangents)


def _pair_outputs_of(implementation, space, law, scene):
    """(kc, μ, a position shift) -> every floating output of the pair pass (the record too)."""
    def of(parameters):
        kc, mu, shift = parameters[0], parameters[1], parameters[2]
        arguments = (scene.radius_m, scene.position_m + shift * 1e-6, *scene.arguments()[2:])
        result = implementation(space, law.with_adhesion_and_friction(kc, mu), *arguments, TIME_STEP_S)
        return {
            "force_N": result.force_N, "torque_Nm": result.torque_Nm, "largest_overlap_m": result.largest_overlap_m,
            "max_overlap_m": result.history.max_overlap_m, "tangential_spring_m": result.history.tangential_spring_m,
            "overlap_m": result.record.overlap_m, "normal_force_N": result.record.normal_force_N,
            "tangential_force_N": result.record.tangential_force_N,
        }

    return of


def assert_jacobians_agree(native_of, reference_of, parameters: jax.Array) -> None:
    """`jacfwd` of the native path takes the tangent pass (the `pair_pass_tangents` primitive) and equals the
    reference's to round-off (1e-11 of each output's largest derivative), and is finite."""
    assert "pair_pass_tangents" in str(jax.make_jaxpr(jax.jacfwd(native_of))(parameters))
    native = jax.jit(jax.jacfwd(native_of))(parameters)
    reference = jax.jit(jax.jacfwd(reference_of))(parameters)
    for name, value in reference.items():
        value, found = np.asarray(value), np.asarray(native[name])
        assert np.all(np.isfinite(found)), name
        scale = np.max(np.abs(value), axis=tuple(range(value.ndim - 1)), initial=0.0)
        assert np.all(np.abs(found - value) <= 1e-11 * scale + 1e-300), name


@pytest.mark.parametrize("law_name", list(LAWS))
@pytest.mark.parametrize("space_name", list(SPACES))
def test_tangent_passes_equal_the_references_derivatives(space_name, law_name):
    """Three tangents (kc, μ and a shift of every position): `jacfwd` carries them in one tangent pass of two and
    one of one, and gives the reference's derivatives of every output, for every space and law."""
    space, law = SPACES[space_name], LAWS[law_name]
    scene = random_scene(space, seed=12, pair_count=800)
    kc = float(np.asarray(law.adhesion.adhesive_stiffness_N_per_m))
    mu = float(np.asarray(law.tangential.friction_coefficient))
    parameters = jnp.asarray([kc if kc > 0 else 50.0, mu, 0.0])
    assert_jacobians_agree(_pair_outputs_of(pair_pass, space, law, scene), _pair_outputs_of(reference_pair_pass, space, law, scene), parameters)


def test_walls_tangent_pass_equals_the_references_derivatives():
    arguments = random_walls_scene(seed=13, count=2000)

    def outputs_of(implementation):
        def of(parameters):
            law = luding_law().with_adhesion_and_friction(parameters[0], parameters[1])
            result = implementation(WALLS, law, arguments[0], arguments[1] + parameters[2] * 1e-6, *arguments[2:], TIME_STEP_S)
            return walls_outputs_of(result)

        return of

    assert_jacobians_agree(outputs_of(walls_pass), outputs_of(reference_walls_pass), jnp.asarray([80.0, 0.3, 0.0]))


def test_tangents_under_vmap_over_laws_are_each_members():
    """`vmap` of `jacfwd` over laws (batched primals: each member's tangents) equals the reference member by member."""
    space = SPACES["periodic box"]
    scene = random_scene(space, seed=14, pair_count=600)
    members = jnp.asarray([[0.0, 0.05, 0.0], [40.0, 0.3, 0.0], [200.0, 0.6, 0.0]])
    native = jax.jit(jax.vmap(jax.jacfwd(_pair_outputs_of(pair_pass, space, luding_law(), scene))))(members)
    for member, parameters in enumerate(members):
        reference = jax.jacfwd(_pair_outputs_of(reference_pair_pass, space, luding_law(), scene))(parameters)
        for name, value in reference.items():
            np.testing.assert_allclose(native[name][member], value, rtol=0, atol=1e-11 * float(np.max(np.abs(value)) + 1e-300), err_msg=name)


def test_float32_derivatives_are_the_references():
    """The tangent pass is float64 only: a float32 pass's derivatives are `jax.jvp` of the reference."""
    space = SPACES["free"]
    scene = random_scene(space, seed=15, dtype=jnp.float32, pair_count=400)

    def of(implementation):
        def force(mu):
            law = luding_law().with_adhesion_and_friction(jnp.float32(50.0), mu)
            return implementation(space, law, *scene.arguments(), TIME_STEP_S).force_N

        return force

    native = jax.jacfwd(of(pair_pass))
    assert "pair_pass_tangents" not in str(jax.make_jaxpr(native)(jnp.float32(0.3)))
    np.testing.assert_allclose(jax.jit(native)(jnp.float32(0.3)), jax.jacfwd(of(reference_pair_pass))(jnp.float32(0.3)), rtol=1e-4, atol=1e-4)


def test_engine_with_the_kernel_follows_the_jax_law():
    scene = compressed_box_scene()
    box_m, periodic = COMPRESSED_BOX_WIDTH_M, COMPRESSED_PERIODIC
    assert scene.system.contact_implementation == "native"
    _, native = run_chunks(scene, 4, 250)
    jax_scene = dataclasses.replace(scene, system=dataclasses.replace(scene.system, contact_implementation="jax"))
    _, reference = run_chunks(jax_scene, 4, 250)
    difference = np.asarray(native.motion.position_m) - np.asarray(reference.motion.position_m)
    difference -= np.where(periodic, box_m * np.round(difference / box_m), 0.0)
    assert np.max(np.abs(difference)) <= 1e-12 * box_m
    assert int(native.step) == int(reference.step) == 1000
    touching = lambda state: {tuple(pair) for pair, overlap in zip(np.asarray(state.contacts.pairs), np.asarray(state.contacts.history.max_overlap_m)) if overlap > 0}  # noqa: E731
    assert touching(native) == touching(reference) and len(touching(native)) > 300


def _target_in_subprocess(environment: dict[str, str]) -> subprocess.CompletedProcess:
    code = (
        "import jax.numpy as jnp\n"
        "from jdem.simulate.native_library import kernel_targets\n"
        "from jdem.contact.law import luding_law\n"
        "from jdem.simulate.pair_pass import pair_pass\n"
        "import test_pair_pass as t\n"
        "print('target', kernel_targets())\n"
        "space = t.SPACES['periodic box']\n"
        "result = pair_pass(space, luding_law(), *t.random_scene(space, 1, pair_count=100).arguments(), 1e-5)\n"
        "print('finite', bool(jnp.all(jnp.isfinite(result.force_N))))\n"
    )
    tests = os.path.dirname(__file__)
    return subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, **environment, "PYTHONPATH": tests},
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tests,
    )


def test_without_the_kernel_the_reference_runs(tmp_path):
    switched_off = _target_in_subprocess({"JDEM_NATIVE_KERNEL": "0"})
    assert switched_off.returncode == 0, switched_off.stderr
    assert "target None" in switched_off.stdout and "finite True" in switched_off.stdout
    no_compiler = _target_in_subprocess({"CXX": str(tmp_path / "no-such-compiler"), "XDG_CACHE_HOME": str(tmp_path)})
    assert no_compiler.returncode == 0, no_compiler.stderr
    assert "target None" in no_compiler.stdout and "finite True" in no_compiler.stdout
    assert "native contact kernels are not available" in no_compiler.stderr and "no-such-compiler" in no_compiler.stderr
