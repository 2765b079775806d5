"""The many-particle engine: state, forces, one step, and chunks of steps under `lax.scan`.

`System` is the static description of a simulation (space, walls, gravity,
time step, contact-list sizes); `SimulationState` is everything that evolves
(motion, contact list with history, per-wall history, time, step count). The
contact law and the `Particles` are passed as arguments, so both can be
differentiated or batched with `vmap`.

One step (see `jdem.simulate.integrator`): half kick, drift, then in the force
evaluation: fixed particles take their prescribed kinematics, particles wrap
into the primary cell (sector images rotate v, ω, a, α and the tangential
springs of their contacts), the contact list is rebuilt if the skin is used
up, and the contact law gives forces and the new history; then the second
half kick.

`run_chunk` runs a chunk from the host and handles contact-list overflow: it grows
the capacities, rebuilds the list from the chunk's start state (re-keying the
history) and redoes the chunk, so that no contact is ever dropped. The growth
itself is `grow_until_fits` (grow `system.contact_list` until a rebuild fits),
which the run driver (`jdem.runs.driver`, the initial state) and the batch
runner (`jdem.simulate.batch`) use too.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Protocol, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jdem.contact.geometry import axial_moment_Nm
from jdem.contact.history import ContactHistory
from jdem.contact.law import ContactLaw
from jdem.simulate.contact_list import ContactList, ContactListSpec, build, clear_overflow, maybe_rebuild
from jdem.errors import SimulationError
from jdem.simulate.integrator import Motion, velocity_verlet_step
from jdem.simulate.pair_pass import ContactImplementation, SlotRecord, WallsPass, pair_pass, walls_pass
from jdem.simulate.particles import Particles
from jdem.pytree import pytree_dataclass, replace, with_floats_as
from jdem.simulate.servo_lid import LidLoad, LidState, ServoLid, lid_acceleration_m_per_s2, lid_load, lid_velocity_m_per_s, no_load
from jdem.simulate.space import PeriodicSector, Space
from jdem.simulate.walls import Wall


@dataclasses.dataclass(frozen=True)
class System:
    """Static description of a simulation (hashable; a change recompiles).

    Attributes:
        space: `jdem.simulate.space` space.
        walls: analytic walls, each with its own contact history.
        gravity_m_per_s2: gravitational acceleration vector (m/s²).
        time_step_s: dt (s).
        contact_list: sizes of the contact list.
        contact_implementation: how pair slots and wall contacts are evaluated and the contact list's
            candidates found, ``"native"`` (the CPU kernels where they apply, default) or ``"jax"`` (JAX
            only); same physics to round-off and the same lists (`jdem.simulate.pair_pass`,
            `jdem.simulate.contact_list`).
        lid: a lid under a normal-stress servo (`jdem.simulate.servo_lid`), or None; its set stress is the
            state's `lid`.
    """

    space: Space
    walls: tuple[Wall, ...]
    gravity_m_per_s2: tuple[float, float, float]
    time_step_s: float
    contact_list: ContactListSpec
    contact_implementation: ContactImplementation = "native"
    lid: ServoLid | None = None


@pytree_dataclass
class SimulationState:
    """Everything that evolves. N particles, C pair slots, W walls.

    Attributes:
        motion: positions, velocities, angular velocities, accelerations, each (N, 3).
        contacts: `ContactList` with the pair history.
        wall_history: W `ContactHistory`s, shapes (N,) and (N, 3).
        time_s: simulated time (s), ().
        step: steps taken, () int64.
        lid: the servo's set stress of a system with a lid (`jdem.simulate.servo_lid.LidState`), else None.
    """

    motion: Motion
    contacts: ContactList
    wall_history: tuple[ContactHistory, ...]
    time_s: Array
    step: Array
    lid: LidState | None = None


@pytree_dataclass
class ContactNetwork:
    """Forces of every pair slot at the last evaluation (for output), C = pair capacity.

    Attributes:
        pairs: (C, 2) int32 (sentinel N where empty).
        overlap_m: (C,) δ (m), ≤ 0 where not touching.
        normal_force_N: (C,) f_n (N).
        tangential_force_N: (C, 3) f_t on the first particle (N).
        branch: (C,) int8 `NormalBranch`.
        max_overlap_m: (C,) δ_max after the step (m).
    """

    pairs: Array
    overlap_m: Array
    normal_force_N: Array
    tangential_force_N: Array
    branch: Array
    max_overlap_m: Array


@pytree_dataclass
class ChunkDiagnostics:
    """Reductions over one chunk of steps, computed on the device.

    Attributes:
        kinetic_energy_J: translational + rotational kinetic energy of free particles at the end (J).
        max_overlap_over_min_radius: largest δ/a_min of any contact during the chunk.
        contact_count: touching pairs at the end.
        wall_contact_count: touching particle–wall contacts at the end.
        overflow: a contact-list build overflowed its capacity.
        nonfinite: a position, velocity or force became NaN or Inf.
        needed_pairs, needed_per_cell: what the last build needed (for growth).
        rebuilds: contact-list builds so far.
        wall_force_N: (W, 3) force of each analytic wall on the particles, mean over the chunk's steps (N).
        moving_boundary_torque_Nm: axial torque (about z) on the free particles from the moving boundary
            (fixed particles with a nonzero wall rotation and analytic-wall contacts with a nonzero surface
            velocity), mean over the chunk's steps (N m).
        resting_boundary_torque_Nm: the same from the resting boundary (N m). In a steady state the two
            balance; their sum is the rate of change of the free particles' axial angular momentum.
        lid_force_N: (3,) force of the free particles on the servo lid, mean over the chunk's steps (N);
            zero without a lid.
        lid_axial_torque_Nm: () their axial moment about z, mean over the chunk's steps (N m).
    """

    kinetic_energy_J: Array
    max_overlap_over_min_radius: Array
    contact_count: Array
    wall_contact_count: Array
    overflow: Array
    nonfinite: Array
    needed_pairs: Array
    needed_per_cell: Array
    rebuilds: Array
    wall_force_N: Array
    moving_boundary_torque_Nm: Array
    resting_boundary_torque_Nm: Array
    lid_force_N: Array
    lid_axial_torque_Nm: Array


@pytree_dataclass
class BoundaryLoad:
    """What the boundary does to the particles in one force evaluation (W walls).

    Attributes:
        wall_force_N: (W, 3) total force of each analytic wall on the particles (N).
        moving_torque_Nm: () axial torque on the free particles from the moving boundary (N m).
        resting_torque_Nm: () the same from the resting boundary (N m).
        lid: what the free particles do to the servo lid (zeros without one).
    """

    wall_force_N: Array
    moving_torque_Nm: Array
    resting_torque_Nm: Array
    lid: LidLoad


def pair_forces(
    space: Space,
    law: ContactLaw,
    particles: Particles,
    motion: Motion,
    contacts: ContactList,
    time_step_s: float,
    implementation: ContactImplementation = "native",
    record: Array | bool = True,
    recorded: SlotRecord | None = None,
) -> tuple[Array, Array, ContactList, ContactNetwork, Array]:
    """Forces and torques (N, 3) from all pairs, the updated list, the network, and the largest overlap of
    any slot () (m, −1 if none is active).

    `implementation` chooses how the slots are evaluated; the network's slot record is this evaluation's if
    `record`, else `recorded` (`jdem.simulate.pair_pass.pair_pass`)."""
    forces = pair_pass(
        space,
        law,
        particles.radius_m,
        motion.position_m,
        motion.velocity_m_per_s,
        motion.angular_velocity_rad_per_s,
        contacts.pairs,
        contacts.history,
        time_step_s,
        implementation,
        record,
        recorded,
    )
    contacts = replace(contacts, history=forces.history)
    return forces.force_N, forces.torque_Nm, contacts, network_of(contacts, forces.record), forces.largest_overlap_m


def network_of(contacts: ContactList, record: SlotRecord) -> ContactNetwork:
    """The `ContactNetwork` of a list after its evaluation (its pairs and new δ_max) and that evaluation's record."""
    return ContactNetwork(
        pairs=contacts.pairs,
        overlap_m=record.overlap_m,
        normal_force_N=record.normal_force_N,
        tangential_force_N=record.tangential_force_N,
        branch=record.branch,
        max_overlap_m=contacts.history.max_overlap_m,
    )


def slot_record(network: ContactNetwork) -> SlotRecord:
    """The part of `network` that is not its list's (see `network_of`): what a loop of steps carries."""
    return SlotRecord(network.overlap_m, network.normal_force_N, network.tangential_force_N, network.branch)


def wall_forces(
    walls: tuple[Wall, ...],
    law: ContactLaw,
    particles: Particles,
    motion: Motion,
    wall_history: tuple[ContactHistory, ...],
    time_step_s: float,
    implementation: ContactImplementation = "native",
) -> WallsPass:
    """The forces, torques and new histories of the walls' contacts with the free particles, and the sums over
    the particles that a step needs (`jdem.simulate.pair_pass.WallsPass`; `implementation` chooses how they are
    evaluated, `jdem.simulate.pair_pass.walls_pass`)."""
    return walls_pass(
        walls, law, particles.radius_m, motion.position_m, motion.velocity_m_per_s, motion.angular_velocity_rad_per_s,
        ~particles.fixed, wall_history, time_step_s, implementation,
    )


def wall_contact_count(walls: tuple[Wall, ...], particles: Particles, position_m: Array) -> Array:
    """() int32: the touching particle–wall contacts at `position_m` (free particles with a − d > 0, as the wall
    pass counts them): the count of a step's wall contacts, from the positions its forces were evaluated at."""
    count = jnp.int32(0)
    for wall in walls:
        distance, _, _ = wall.contact(position_m)
        count = count + jnp.sum(~particles.fixed & (particles.radius_m - distance > 0.0), dtype=jnp.int32)
    return count


def motion_nonfinite(motion: Motion) -> Array:
    """() bool: a position, velocity or acceleration (linear or angular) is NaN or Inf.

    A NaN or Inf force or torque on a free particle is in its acceleration and, from the next step on, in its
    velocity and position, which nothing resets: the motion at the end of a chunk shows any that arose in
    it, so a chunk checks once, at its end, not at every step.
    """
    return ~jnp.all(jnp.isfinite(jnp.concatenate([jnp.ravel(leaf) for leaf in jax.tree_util.tree_leaves(motion)])))


def kinetic_energy_J(particles: Particles, motion: Motion) -> Array:
    """Translational + rotational kinetic energy of the free particles (J)."""
    free = ~particles.fixed
    translational = 0.5 * particles.mass_kg * jnp.sum(motion.velocity_m_per_s**2, axis=-1)
    rotational = 0.5 * particles.inertia_kg_m2 * jnp.sum(motion.angular_velocity_rad_per_s**2, axis=-1)
    return jnp.sum(jnp.where(free, translational + rotational, 0.0))


@pytree_dataclass
class _StepStatistics:
    max_overlap_over_min_radius: Array
    boundary: BoundaryLoad


def _boundary_load(
    particles: Particles, motion: Motion, pair_force_N: Array, pair_torque_Nm: Array, walls: WallsPass, lid: LidLoad
) -> BoundaryLoad:
    """The boundary's load on the free particles: the walls' forces, and the axial torques of the walls and of the
    fixed particles, split into moving and resting parts, each summed in one pass over the particles.

    A fixed particle k exerts on the free particles minus the axial moment of the
    pair forces it receives, −[(x_k × F_k)_z + T_k,z]: the two forces of a pair
    act at the same contact point (fixed–fixed pairs are never in the list).
    """
    moment = -axial_moment_Nm(motion.position_m, pair_force_N, pair_torque_Nm)
    moving = particles.fixed & (particles.wall_rotation_rad_per_s != 0.0)
    resting = particles.fixed & ~moving
    return BoundaryLoad(
        wall_force_N=walls.force_by_wall_N,
        moving_torque_Nm=walls.moving_moment_Nm + jnp.sum(jnp.where(moving, moment, 0.0)),
        resting_torque_Nm=walls.resting_moment_Nm + jnp.sum(jnp.where(resting, moment, 0.0)),
        lid=lid,
    )


def _evaluate(
    system: System,
    law: ContactLaw,
    particles: Particles,
    motion: Motion,
    contacts: ContactList,
    wall_history: tuple[ContactHistory, ...],
    lid_state: LidState | None,
    time_step_s: float,
    record: Array | bool = True,
    recorded: SlotRecord | None = None,
) -> tuple[Motion, ContactList, tuple[ContactHistory, ...], ContactNetwork, _StepStatistics]:
    """Forces at the current positions; returns the motion with new accelerations (`record`, `recorded`:
    the network's slot record, as in `pair_forces`). A system's lid gets the servo's acceleration
    (`jdem.simulate.servo_lid`) in z, at the set stress of `lid_state`."""
    force, torque, contacts, network, largest_pair_overlap = pair_forces(
        system.space, law, particles, motion, contacts, time_step_s, system.contact_implementation, record, recorded
    )
    walls = wall_forces(system.walls, law, particles, motion, wall_history, time_step_s, system.contact_implementation)
    wall_history = walls.history
    lid = system.lid
    load = no_load(force.dtype) if lid is None else lid_load(lid, motion.position_m, force, torque)
    boundary = _boundary_load(particles, motion, force, torque, walls, load)
    force, torque = force + walls.force_N, torque + walls.torque_Nm
    free = ~particles.fixed[:, None]
    gravity = jnp.asarray(system.gravity_m_per_s2, force.dtype)
    acceleration = jnp.where(free, force * particles.inverse_mass_per_kg[:, None] + gravity, 0.0)
    if lid is not None:
        lid_acceleration = lid_acceleration_m_per_s2(lid, lid_state, load, lid_velocity_m_per_s(lid, motion.velocity_m_per_s))
        acceleration = acceleration.at[lid.rows, 2].set(lid_acceleration)
    angular_acceleration = torque * particles.inverse_inertia[:, None]
    motion = replace(motion, acceleration_m_per_s2=acceleration, angular_acceleration_rad_per_s2=angular_acceleration)
    max_overlap = jnp.maximum(largest_pair_overlap, walls.largest_overlap_m)
    statistics = _StepStatistics(max_overlap_over_min_radius=max_overlap / jnp.min(particles.radius_m), boundary=boundary)
    return motion, contacts, wall_history, network, statistics


def _wrap_motion(space: Space, motion: Motion) -> tuple[Motion, Array]:
    """Map particles into the primary cell and rotate their vectors; also returns the turns (N,) (`Space.wrap`)."""
    position, turns = space.wrap(motion.position_m)
    return _moved_motion(space, motion, position, turns), turns


def _moved_motion(space: Space, motion: Motion, position_m: Array, turns: Array) -> Motion:
    """The motion at the mapped positions `position_m`, its vectors rotated by `turns` (N,)."""
    return Motion(
        position_m=position_m,
        velocity_m_per_s=space.rotate(motion.velocity_m_per_s, turns),
        angular_velocity_rad_per_s=space.rotate(motion.angular_velocity_rad_per_s, turns),
        acceleration_m_per_s2=space.rotate(motion.acceleration_m_per_s2, turns),
        angular_acceleration_rad_per_s2=space.rotate(motion.angular_acceleration_rad_per_s2, turns),
    )


def _wrap(
    space: Space,
    motion: Motion,
    contacts: ContactList,
    wall_history: tuple[ContactHistory, ...],
    batch_axis_name: str | tuple[str, ...] | None = None,
) -> tuple[Motion, ContactList, tuple[ContactHistory, ...]]:
    """Map particles into the primary cell; rotate their vectors, their pair and wall contacts' springs and,
    in a periodic sector, the contact list's reference positions (so that a crossing of the seam is no move
    for the rebuild test: the pairs stay valid, their images are taken at every evaluation).

    A pair's spring lives in the frame of its first particle; a wall contact's in its particle's. In a
    periodic sector few steps move a particle across the seam: the rotations run under a `lax.cond` only
    when one did (for a batch, when one did in any member, as `maybe_rebuild` decides), which spares a
    small cell a pass over every vector at every step.
    """
    if not isinstance(space, PeriodicSector):
        return _wrapped(space, *_wrap_motion(space, motion), contacts, wall_history)
    turns = space.turns(motion.position_m)  # what `PeriodicSector.wrap` takes, once for the test and the rotations
    turned = jnp.any(turns != 0)
    if batch_axis_name is not None:
        turned = jax.lax.psum(turned.astype(jnp.int32), batch_axis_name) > 0
    return jax.lax.cond(
        turned,
        lambda: _wrapped(
            space, _moved_motion(space, motion, space.rotate(motion.position_m, turns), turns), turns, contacts, wall_history
        ),
        lambda: (motion, contacts, wall_history),
    )


def _wrapped(
    space: Space, motion: Motion, turns: Array, contacts: ContactList, wall_history: tuple[ContactHistory, ...]
) -> tuple[Motion, ContactList, tuple[ContactHistory, ...]]:
    """The wrapped `motion` with the contacts' springs and reference positions rotated by its wrap's `turns` (N,)."""
    position = motion.position_m
    first = jnp.minimum(contacts.pairs[:, 0], position.shape[0] - 1)
    spring = space.rotate(contacts.history.tangential_spring_m, turns[first])
    wall_history = tuple(
        replace(history, tangential_spring_m=space.rotate(history.tangential_spring_m, turns)) for history in wall_history
    )
    contacts = replace(
        contacts,
        history=replace(contacts.history, tangential_spring_m=spring),
        reference_position_m=space.rotate(contacts.reference_position_m, turns),
    )
    return motion, contacts, wall_history


def initialize(
    system: System,
    law: ContactLaw,
    particles: Particles,
    position_m: Array,
    velocity_m_per_s: Array | None = None,
    angular_velocity_rad_per_s: Array | None = None,
    dtype: jnp.dtype = jnp.float64,
    lid: LidState | None = None,
) -> SimulationState:
    """The state at t = 0: a fresh contact list and the initial accelerations.

    `dtype` is the float type of the motion and the contact history (float64
    by default, spec section 6); time is always float64. The initial force
    evaluation uses dt = 0, so it records δ_max of existing overlaps but does
    not advance the tangential springs. `lid`: the servo's set stress, required
    for (and only for) a system with a lid. Raises `ValueError` otherwise.
    """
    if (system.lid is None) != (lid is None):
        raise ValueError("initialize: a system with a lid needs its LidState (`lid`), and one without a lid none")
    position = jnp.asarray(position_m, dtype)
    zeros = jnp.zeros_like(position)
    motion = Motion(
        position_m=position,
        velocity_m_per_s=zeros if velocity_m_per_s is None else jnp.asarray(velocity_m_per_s, dtype),
        angular_velocity_rad_per_s=zeros if angular_velocity_rad_per_s is None else jnp.asarray(angular_velocity_rad_per_s, dtype),
        acceleration_m_per_s2=zeros,
        angular_acceleration_rad_per_s2=zeros,
    )
    motion, _ = _wrap_motion(system.space, motion)
    return _initial_state(system, law, particles, motion, lid)


def with_float_type(state: SimulationState, dtype: jnp.dtype) -> SimulationState:
    """`state` as a run of float type `dtype` carries it (`initialize`'s `dtype`): the motion, the contact list's and
    the walls' histories in `dtype`; the time (float64), the step and the servo's state as they are."""
    return dataclasses.replace(
        state, motion=with_floats_as(state.motion, dtype), contacts=with_floats_as(state.contacts, dtype),
        wall_history=with_floats_as(state.wall_history, dtype),
    )


@functools.partial(jax.jit, static_argnums=(0,))
def _initial_state(
    system: System, law: ContactLaw, particles: Particles, motion: Motion, lid: LidState | None
) -> SimulationState:
    """A fresh contact list and zero wall history at `motion`'s (wrapped) positions, and the forces at dt = 0.

    Jitted (per system), so that `initialize` and `run_chunk`'s re-initialization give the same bits.
    """
    dtype = motion.position_m.dtype
    contacts = build(
        system.space, system.contact_list, motion.position_m, particles.radius_m, particles.fixed,
        implementation=system.contact_implementation,
    )
    wall_history = tuple(ContactHistory.zeros((particles.count,), dtype) for _ in system.walls)
    motion, contacts, wall_history, _, _ = _evaluate(system, law, particles, motion, contacts, wall_history, lid, 0.0)
    return SimulationState(motion, contacts, wall_history, jnp.zeros(()), jnp.zeros((), jnp.int64), lid)


_jitted_build = jax.jit(build, static_argnums=(0, 1), static_argnames=("implementation",))  # (space, spec) are static


def _regrow_initial_state(
    system: System, law: ContactLaw, particles: Particles, state: SimulationState
) -> tuple[System, SimulationState]:
    """Redo `initialize` with capacities that fit, for an initial state whose contact list overflowed.

    Such a state's first force evaluation missed the pairs that did not fit
    (wrong accelerations and δ_max), so restoring it cannot repair it; its
    motion still holds the initial positions and velocities, so the state is
    evaluated again from them with a fresh list.
    """
    if int(state.step) != 0:
        raise SimulationError(
            f"the contact list of the state at step {int(state.step)} overflowed before the chunk started "
            "(only a state made by initialize may carry an overflowed list)"
        )
    def fresh_list(system: System) -> ContactList:
        return _jitted_build(
            system.space, system.contact_list, state.motion.position_m, particles.radius_m, particles.fixed,
            implementation=system.contact_implementation,
        )

    system, _ = grow_until_fits(system, fresh_list, needs=state.contacts)
    return system, _initial_state(system, law, particles, state.motion, state.lid)


def make_step(
    system: System, batch_axis_name: str | tuple[str, ...] | None = None
) -> Callable[..., tuple[SimulationState, tuple[ContactNetwork, _StepStatistics]]]:
    """A pure function advancing the state by one step of `system.time_step_s`:
    `step(state, law, particles, recorded=None, record=True) -> (state, (network, statistics))`.

    The network's slot record is the step's own if `record`, else `recorded` (a `SlotRecord`; the empty
    one if None): a loop that needs the network of its last step only carries the record and records at
    its last step, so that the native pair kernel stores the slots' record once (`pair_forces`).

    `batch_axis_name`: for a step traced under `jax.vmap(..., axis_name=batch_axis_name)` (a batch of
    parameter sets or states): the contact-list rebuild is then decided for the whole batch
    (`jdem.simulate.contact_list.maybe_rebuild`). A plain vmap without it works but rebuilds at every step.
    A tuple of names reduces the decision over all of them (a vmap inside a `jax.shard_map`: the local
    members' axis and the mesh's).
    """
    dt = system.time_step_s
    space, spec = system.space, system.contact_list

    def step(
        state: SimulationState,
        law: ContactLaw,
        particles: Particles,
        recorded: SlotRecord | None = None,
        record: Array | bool = True,
    ):
        previous_position = state.motion.position_m
        fixed = particles.fixed[:, None]

        def accelerate(motion: Motion):
            position, velocity, angular_velocity = particles.prescribed_kinematics(previous_position, dt)
            if system.lid is not None:  # the lid's particles keep their drift and velocity (the servo's)
                rows = system.lid.rows
                position = position.at[rows].set(motion.position_m[rows])
                velocity = velocity.at[rows].set(motion.velocity_m_per_s[rows])
            motion = replace(
                motion,
                position_m=jnp.where(fixed, position, motion.position_m),
                velocity_m_per_s=jnp.where(fixed, velocity, motion.velocity_m_per_s),
                angular_velocity_rad_per_s=jnp.where(fixed, angular_velocity, motion.angular_velocity_rad_per_s),
            )
            motion, contacts, wall_history = _wrap(space, motion, state.contacts, state.wall_history, batch_axis_name)
            contacts = maybe_rebuild(
                space, spec, contacts, motion.position_m, particles.radius_m, particles.fixed, batch_axis_name,
                system.contact_implementation,
            )
            motion, contacts, wall_history, network, statistics = _evaluate(
                system, law, particles, motion, contacts, wall_history, state.lid, dt, record, recorded
            )
            return motion, (contacts, wall_history, network, statistics)

        motion, (contacts, wall_history, network, statistics) = velocity_verlet_step(state.motion, accelerate, dt)
        new_state = SimulationState(motion, contacts, wall_history, state.time_s + dt, state.step + 1, state.lid)
        return new_state, (network, statistics)

    return step


@functools.lru_cache(maxsize=32)
def compiled_chunk(system: System, num_steps: int, batch_axis_name: str | tuple[str, ...] | None = None) -> Callable:
    """A jitted function running `num_steps` steps: (state, law, particles) -> (state, network, diagnostics).

    The network is that of the last step. Cached per (system, num_steps, batch_axis_name). For a batch,
    `jax.vmap(compiled_chunk(system, n, "batch"), in_axes=(0, 0, None), axis_name="batch")` (see `make_step`).
    """
    step = make_step(system, batch_axis_name)

    def chunk(state: SimulationState, law: ContactLaw, particles: Particles):
        def body(carry, index):
            state, largest, recorded, boundary_sum = carry
            state, (network, statistics) = step(state, law, particles, recorded, index == num_steps - 1)
            carry = (
                state,
                jnp.maximum(largest, statistics.max_overlap_over_min_radius),
                slot_record(network),
                jax.tree_util.tree_map(jnp.add, boundary_sum, statistics.boundary),
            )
            return carry, None

        # The last step's slot record rides in the carry (not stacked per step), so memory does not grow with
        # num_steps; only the last step writes it, and the network is built from it and the final list.
        _, (_, statistics_shape) = jax.eval_shape(step, state, law, particles)
        initial = (
            state,
            jnp.zeros((), state.motion.position_m.dtype),
            SlotRecord.empty(state.contacts.pairs.shape[0], state.motion.position_m.dtype),
            jax.tree_util.tree_map(lambda leaf: jnp.zeros(leaf.shape, leaf.dtype), statistics_shape.boundary),
        )
        (state, largest, recorded, boundary_sum), _ = jax.lax.scan(body, initial, jnp.arange(num_steps))
        boundary = jax.tree_util.tree_map(lambda total: total / num_steps, boundary_sum)
        contacts = state.contacts
        network = network_of(contacts, recorded)
        diagnostics = ChunkDiagnostics(
            kinetic_energy_J=kinetic_energy_J(particles, state.motion),
            max_overlap_over_min_radius=largest,
            contact_count=jnp.sum(network.overlap_m > 0.0, dtype=jnp.int32),
            wall_contact_count=wall_contact_count(system.walls, particles, state.motion.position_m),
            overflow=contacts.overflow,
            nonfinite=motion_nonfinite(state.motion),
            needed_pairs=contacts.needed_pairs,
            needed_per_cell=contacts.needed_per_cell,
            rebuilds=contacts.rebuilds,
            wall_force_N=boundary.wall_force_N,
            moving_boundary_torque_Nm=boundary.moving_torque_Nm,
            resting_boundary_torque_Nm=boundary.resting_torque_Nm,
            lid_force_N=boundary.lid.force_N,
            lid_axial_torque_Nm=boundary.lid.axial_torque_Nm,
        )
        return state, network, diagnostics

    return jax.jit(chunk)


def with_capacity(system: System, state: SimulationState, particles: Particles, spec: ContactListSpec) -> tuple[System, SimulationState]:
    """The system with new contact-list sizes, and the state's list rebuilt for them (history re-keyed)."""
    system = dataclasses.replace(system, contact_list=spec)
    contacts = _jitted_build(
        system.space, spec, state.motion.position_m, particles.radius_m, particles.fixed, clear_overflow(state.contacts),
        implementation=system.contact_implementation,
    )
    return system, replace(state, contacts=contacts)


class CapacityNeeds(Protocol):
    """What contact-list builds record about their capacities: a `ContactList` or a `ChunkDiagnostics`, either
    possibly batched (then each attribute has a leading member axis)."""

    overflow: Array  # a build overflowed, () bool or (B,)
    needed_pairs: Array  # the most pair slots a build needed, () int32 or (B,)
    needed_per_cell: Array  # the largest cell occupancy a build found, () int32 or (B,)


Rebuilt = TypeVar("Rebuilt", ContactList, SimulationState)


def _capacity_needs(rebuilt: ContactList | SimulationState | ChunkDiagnostics) -> CapacityNeeds:
    """The record of capacity needs in `rebuilt`: a state's contact list, else `rebuilt` itself."""
    return rebuilt.contacts if isinstance(rebuilt, SimulationState) else rebuilt


def overflowed(needs: CapacityNeeds) -> bool:
    """Whether any build (of any batch member) overflowed its capacities."""
    return bool(np.any(np.asarray(needs.overflow)))


def _grown_for(system: System, needs: CapacityNeeds) -> System:
    """`system` with `ContactListSpec.grown` capacities for the largest need of any batch member."""
    needed_pairs = int(np.max(np.asarray(needs.needed_pairs)))
    needed_per_cell = int(np.max(np.asarray(needs.needed_per_cell)))
    return dataclasses.replace(system, contact_list=system.contact_list.grown(needed_pairs, needed_per_cell))


def grow_until_fits(
    system: System, rebuild: Callable[[System], Rebuilt], needs: CapacityNeeds | None = None
) -> tuple[System, Rebuilt]:
    """Grow `system.contact_list` until `rebuild(system)` does not overflow: (the grown system, that rebuild).

    `rebuild` builds the contact list(s) for a system's capacities: a `ContactList` or a `SimulationState`
    (its `contacts`), batched or not (a batch fits when no member overflows; it grows to the largest need of
    any member). Each growth is `ContactListSpec.grown(needed_pairs, needed_per_cell)` of the last build's
    needs. Without `needs`, `rebuild(system)` is tried first at the given capacities; with `needs` (what an
    overflowed build needed, e.g. a chunk's `ChunkDiagnostics`), the first growth is to those and `rebuild`
    is called only for grown systems. `rebuild` is called once per growth, so it can count them.
    """
    if needs is None:
        rebuilt = rebuild(system)
        needs = _capacity_needs(rebuilt)
    elif not overflowed(needs):
        raise ValueError("grow_until_fits: `needs` did not overflow, there is nothing to grow")
    while overflowed(needs):
        system = _grown_for(system, needs)
        rebuilt = rebuild(system)
        needs = _capacity_needs(rebuilt)
    return system, rebuilt


def run_chunk(
    system: System, state: SimulationState, law: ContactLaw, particles: Particles, num_steps: int
) -> tuple[System, SimulationState, ContactNetwork, ChunkDiagnostics]:
    """Run one chunk; on overflow, grow the capacities, rebuild from the chunk's start and redo it.

    Returns the (possibly grown) system with the new state. Raises
    `SimulationError` if a position or force became NaN or Inf. An initial
    state whose list overflowed in `initialize` is first re-initialized with
    grown capacities (its forces at t = 0 had missed pairs).
    """
    if bool(state.contacts.overflow):
        system, state = _regrow_initial_state(system, law, particles, state)
    while True:
        new_state, network, diagnostics = compiled_chunk(system, num_steps)(state, law, particles)
        if not overflowed(diagnostics):
            break
        del new_state, network  # the overflowed chunk's results, not held through the growth and the redo
        start = state  # grow until the list rebuilt at the chunk's start (history re-keyed from it) fits

        def rebuilt_at_start(system: System, start: SimulationState = start) -> SimulationState:
            return with_capacity(system, start, particles, system.contact_list)[1]

        system, state = grow_until_fits(system, rebuilt_at_start, needs=diagnostics)
    if bool(diagnostics.nonfinite):
        raise SimulationError(
            f"a position or force became NaN/Inf between t = {float(state.time_s):.6g} s and "
            f"t = {float(new_state.time_s):.6g} s (likely cause: time step too large or overlapping initial positions)"
        )
    return system, new_state, network, diagnostics

