"""All pair slots of a step in one pass (gathers, nearest images, the contact law, the scatter onto
particles), and every particle's contacts with all the walls in another.

`reference_pair_pass` is the JAX composition, and the definition: gather both particles of each
slot, take j's nearest image and its velocities in i's frame (`space.image`, `space.rotate`),
evaluate `jdem.contact.pair.sphere_pair_response`, and add each slot's force and torques onto i and
(rotated back) onto j with scatter-adds.

`pair_pass` gives the same result from the native kernel where it can (`jdem/simulate/native/
pair_pass.cc`, built by `jdem.simulate.native_library`): on CPU, in a `FreeSpace`, `PeriodicBox`
or `PeriodicSector`, for a law of the parts it knows (`HystereticSpring` or `LinearSpring`,
`LinearAdhesion`, `NormalDashpot`, `TangentialSpring`) with scalar parameters. XLA runs the JAX
composition as about 60 kernels a step, each a pass over the slots with its intermediates written
to memory (docs/performance.md, "What limits jdem now"); the native kernel is one pass in tiles of
32 slots that stay in L1, with the law evaluated in SIMD lanes, over XLA:CPU's threads. It agrees
with the reference to round-off, not bitwise (other fused multiply-adds, another summation order
in the scatter), and gives the same bits on every call whatever the number of threads
(tests/test_pair_pass.py).

Besides forces, torques and the new history, a pass gives each slot's `SlotRecord` (overlap, f_n,
f_t, branch), which only output needs, and the largest overlap. With `record=False` it returns the
`recorded` record it was given instead: a chunk of steps carries the record and records at its last
step only, so the kernel stores the record once a chunk (it writes it over the carried one, keeping
it where not recording) and the engine reduces no slot array for the largest overlap.

`reference_wall_pass` is the same for sphere–wall contacts with one wall: from the wall's distance,
normal and surface velocity at each particle (`Wall.contact`), `sphere_wall_kinematics`, the law and
the torque, per particle (fixed particles have no wall contact). `reference_walls_pass` runs it for
every wall of a cell and adds up what a step needs (`WallsPass`); `walls_pass` gives the same from the
same library's walls kernel under the same conditions (for `PlaneWall` and `CylinderWall`), the
walls' geometry evaluated in the kernel too: one pass over the particles instead of some twenty.

Derivatives are the kernels' own in forward mode and the reference's in reverse mode. The native pass
is a `jax.custom_jvp`: its rule evaluates the primal with the kernel and the tangents with the kernel's
tangent pass (`jdem/simulate/native/dual.h`: the same code on dual numbers, a value and one or two
tangents, float64), so `jax.jvp` and `jax.jacfwd` through a run stay on the native path. Under `vmap`
over tangents only (what `jacfwd` does) the tangents become the dual numbers' lanes: one tangent pass
carries them all, in passes of two. The tangents are a primitive (`pair_pass_tangents`) that is
linear in them, transposed by the reference's linearisation (`jax.vjp` of `jax.jvp` of the
reference), so reverse mode (`jax.grad`) works too and gives the reference's derivatives. The tangent
pass agrees with `jax.jvp` of the reference to round-off (tests/test_pair_pass.py). Where the tangent
pass does not apply (float32 operands, or on other platforms) the rule is `jax.jvp` of the reference.
Under `vmap` the kernel takes the batch axes as leading axes of
every operand (one call for all members). On other platforms (GPU: `jax.lax.platform_dependent`),
for other spaces or laws, without a compiler, or with `implementation="jax"`, `pair_pass` and
`walls_pass` are the references.

Shapes: N particles, C pair slots, W walls.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from jdem.contact.adhesion import LinearAdhesion
from jdem.contact.geometry import axial_moment_Nm, contact_torque, sphere_wall_kinematics
from jdem.contact.history import ContactHistory
from jdem.contact.law import ContactLaw
from jdem.contact.normal import HystereticSpring, LinearSpring, NormalDashpot
from jdem.contact.pair import PairSlots, sphere_pair_response
from jdem.contact.tangential import TangentialSpring
from jdem.pytree import pytree_dataclass
from jdem.simulate.native_library import (
    SPACE_KINDS,
    ContactImplementation,
    check_implementation,
    kernel_targets,
    space_operand,
    walls_operand,
)
from jdem.simulate.space import Space
from jdem.simulate.walls import Wall



@pytree_dataclass
class SlotRecord:
    """What each of C pair slots gave in a pass: the part of its results that only output needs.

    Attributes:
        overlap_m: (C,) δ (m), −1 for an empty slot.
        normal_force_N: (C,) f_n (N), 0 where not touching.
        tangential_force_N: (C, 3) f_t on the first particle (N), in its frame.
        branch: (C,) int8 `NormalBranch`.
    """

    overlap_m: Array
    normal_force_N: Array
    tangential_force_N: Array
    branch: Array

    @staticmethod
    def empty(slot_count: int, dtype: jnp.dtype) -> "SlotRecord":
        """The record of C empty slots (what a pass gives them)."""
        return SlotRecord(
            overlap_m=jnp.full((slot_count,), -1.0, dtype),
            normal_force_N=jnp.zeros((slot_count,), dtype),
            tangential_force_N=jnp.zeros((slot_count, 3), dtype),
            branch=jnp.zeros((slot_count,), jnp.int8),
        )


@pytree_dataclass
class PairPass:
    """What all pair slots do in one step.

    Attributes:
        force_N: (N, 3) total pair force on each particle (N).
        torque_Nm: (N, 3) total pair torque on each particle about its centre (N m).
        record: the slots' `SlotRecord`: this pass's if it was asked to record, else the one it was given.
        history: the slots' updated `ContactHistory`, (C,) and (C, 3).
        largest_overlap_m: () the largest δ of any slot in this pass (m), −1 if none is active.
    """

    force_N: Array
    torque_Nm: Array
    record: SlotRecord
    history: ContactHistory
    largest_overlap_m: Array


@pytree_dataclass
class WallPass:
    """What one wall does to every particle in one step.

    Attributes:
        force_N: (N, 3) the wall's force on each particle (N), zero where not touching.
        torque_Nm: (N, 3) its torque about the particle's centre (N m).
        overlap_m: (N,) δ = a − d (m), −1 on fixed particles.
        history: the contacts' updated `ContactHistory`, (N,) and (N, 3).
    """

    force_N: Array
    torque_Nm: Array
    overlap_m: Array
    history: ContactHistory


@pytree_dataclass
class WallsPass:
    """What all W walls do to the N particles in one step: per particle the sums over the walls, and the sums
    over the particles that a step's statistics need.

    Attributes:
        force_N: (N, 3) total wall force on each particle (zero on fixed particles) (N).
        torque_Nm: (N, 3) total wall torque on each particle about its centre (N m).
        history: W `ContactHistory`s, the walls' new contact histories, shapes (N,) and (N, 3).
        force_by_wall_N: (W, 3) total force of each wall on the particles (N).
        moving_moment_Nm, resting_moment_Nm: () the axial moment about z of the wall forces on the particles,
            Σ (x × F)_z + T_z, from the walls whose surface moves at the contact and from those whose surface
            rests (N m).
        largest_overlap_m: () the largest overlap a − d > 0 of any wall contact (m), 0 if none touches.
    """

    force_N: Array
    torque_Nm: Array
    history: tuple[ContactHistory, ...]
    force_by_wall_N: Array
    moving_moment_Nm: Array
    resting_moment_Nm: Array
    largest_overlap_m: Array


def reference_pair_pass(
    space: Space,
    law: ContactLaw,
    radius_m: Array,
    position_m: Array,
    velocity_m_per_s: Array,
    angular_velocity_rad_per_s: Array,
    pairs: Array,
    history: ContactHistory,
    time_step_s: Array | float,
    record: Array | bool = True,
    recorded: SlotRecord | None = None,
) -> PairPass:
    """The pair pass in JAX (the definition). `pairs` (C, 2) int32 holds the sentinel N in empty slots.

    `record` () bool: whether this pass's `SlotRecord` is returned; if not, `recorded` is (the empty
    record if None). A loop of steps that outputs only its last step's record passes its carried record
    and records at the last step only, so the native kernel stores the record once, not at every step."""
    count = radius_m.shape[0]
    first, second = pairs[:, 0], pairs[:, 1]
    i, j = jnp.minimum(first, count - 1), jnp.minimum(second, count - 1)
    x, v, w = position_m, velocity_m_per_s, angular_velocity_rad_per_s
    image_j, turns = space.image(x[i], x[j])
    slots = PairSlots(
        separation_m=x[i] - image_j,
        radius_i_m=radius_m[i],
        radius_j_m=radius_m[j],
        velocity_i_m_per_s=v[i],
        velocity_j_m_per_s=space.rotate(v[j], turns),
        angular_velocity_i_rad_per_s=w[i],
        angular_velocity_j_rad_per_s=space.rotate(w[j], turns),
        active=first < count,
        history=history,
    )
    response = sphere_pair_response(law, slots, time_step_s)
    force_i = response.force_on_i_N
    force = jnp.zeros_like(x).at[first].add(force_i, mode="drop")
    force = force.at[second].add(space.rotate(-force_i, -turns), mode="drop")
    torque = jnp.zeros_like(x).at[first].add(response.torque_on_i_Nm, mode="drop")
    torque = torque.at[second].add(space.rotate(response.torque_on_j_Nm, -turns), mode="drop")
    this_pass = SlotRecord(response.overlap_m, response.normal_force_N, response.tangential_force_N, response.branch)
    previous = SlotRecord.empty(pairs.shape[0], x.dtype) if recorded is None else recorded
    return PairPass(
        force_N=force,
        torque_Nm=torque,
        record=jax.tree_util.tree_map(lambda new, old: jnp.where(record, new, old), this_pass, previous),
        history=response.history,
        largest_overlap_m=jnp.max(response.overlap_m, initial=-1.0),
    )


def pair_pass(
    space: Space,
    law: ContactLaw,
    radius_m: Array,
    position_m: Array,
    velocity_m_per_s: Array,
    angular_velocity_rad_per_s: Array,
    pairs: Array,
    history: ContactHistory,
    time_step_s: Array | float,
    implementation: ContactImplementation = "native",
    record: Array | bool = True,
    recorded: SlotRecord | None = None,
) -> PairPass:
    """The pair pass: the native kernel where it applies (see the module doc), else `reference_pair_pass`
    (`record`, `recorded`: as there)."""
    if recorded is None:
        recorded = SlotRecord.empty(pairs.shape[0], position_m.dtype)
    arguments = (radius_m, position_m, velocity_m_per_s, angular_velocity_rad_per_s, pairs, history)
    law_structure = _native_law_structure(law, implementation)
    targets = kernel_targets() if law_structure is not None and type(space) in SPACE_KINDS else None
    if targets is None:
        return reference_pair_pass(space, law, *arguments, time_step_s, record, recorded)
    native = NativePass(
        kernel=functools.partial(_call_pair_kernel, targets.pair, space, law_structure),
        tangent_kernel=functools.partial(_call_pair_kernel, targets.pair_tangents, space, law_structure),
        reference=functools.partial(_reference_pair_from_parameters, space, law_structure),
    )
    parameters = _parameters(law, time_step_s, position_m.dtype)
    return _native_pass(native, parameters, *arguments, jnp.asarray(record, bool), recorded)


def reference_wall_pass(
    law: ContactLaw,
    radius_m: Array,
    velocity_m_per_s: Array,
    angular_velocity_rad_per_s: Array,
    distance_m: Array,
    wall_normal: Array,
    surface_velocity_m_per_s: Array,
    active: Array,
    history: ContactHistory,
    time_step_s: Array | float,
) -> WallPass:
    """The wall pass in JAX (the definition): every particle against one wall.

    `distance_m` (N,), `wall_normal` and `surface_velocity_m_per_s` (N, 3) are the wall's
    `contact` at the particles; `active` (N,) bool is False for the particles that take no wall
    force (the fixed ones)."""
    kinematics = sphere_wall_kinematics(
        distance_m, wall_normal, radius_m, velocity_m_per_s, angular_velocity_rad_per_s, surface_velocity_m_per_s
    ).only_where(active)
    forces = law.evaluate(kinematics, history, time_step_s)
    force = forces.force_on_i_N(wall_normal)
    return WallPass(
        force_N=force,
        torque_Nm=contact_torque(radius_m, kinematics.overlap_m, wall_normal, force),
        overlap_m=kinematics.overlap_m,
        history=forces.history,
    )


def reference_walls_pass(
    walls: tuple[Wall, ...],
    law: ContactLaw,
    radius_m: Array,
    position_m: Array,
    velocity_m_per_s: Array,
    angular_velocity_rad_per_s: Array,
    active: Array,
    history: tuple[ContactHistory, ...],
    time_step_s: Array | float,
) -> WallsPass:
    """The walls pass in JAX (the definition): `reference_wall_pass` for each wall at its `contact` with the
    particles, and the sums of `WallsPass`. `active` (N,) bool is False for the fixed particles; `history` holds
    each wall's `ContactHistory`."""
    dtype = position_m.dtype
    force = jnp.zeros_like(position_m)
    torque = jnp.zeros_like(position_m)
    histories, forces_by_wall = [], []
    moving_moment = resting_moment = jnp.zeros((), dtype)
    largest_overlap = jnp.zeros((), dtype)
    for wall, wall_history in zip(walls, history):
        distance, normal, surface_velocity = wall.contact(position_m)
        contact = reference_wall_pass(
            law, radius_m, velocity_m_per_s, angular_velocity_rad_per_s, distance, normal, surface_velocity, active,
            wall_history, time_step_s,
        )
        force = force + contact.force_N
        torque = torque + contact.torque_Nm
        histories.append(contact.history)
        forces_by_wall.append(jnp.sum(contact.force_N, axis=0))
        largest_overlap = jnp.maximum(largest_overlap, jnp.max(contact.overlap_m))  # from 0: the positive ones
        moment = axial_moment_Nm(position_m, contact.force_N, contact.torque_Nm)
        moving = jnp.any(surface_velocity != 0.0, axis=-1)
        moving_moment = moving_moment + jnp.sum(jnp.where(moving, moment, 0.0))
        resting_moment = resting_moment + jnp.sum(jnp.where(moving, 0.0, moment))
    return WallsPass(
        force_N=force,
        torque_Nm=torque,
        history=tuple(histories),
        force_by_wall_N=jnp.stack(forces_by_wall) if forces_by_wall else jnp.zeros((0, 3), dtype),
        moving_moment_Nm=moving_moment,
        resting_moment_Nm=resting_moment,
        largest_overlap_m=largest_overlap,
    )


def walls_pass(
    walls: tuple[Wall, ...],
    law: ContactLaw,
    radius_m: Array,
    position_m: Array,
    velocity_m_per_s: Array,
    angular_velocity_rad_per_s: Array,
    active: Array,
    history: tuple[ContactHistory, ...],
    time_step_s: Array | float,
    implementation: ContactImplementation = "native",
) -> WallsPass:
    """The walls pass: the native kernel where it applies (see the module doc), else `reference_walls_pass`."""
    arguments = (radius_m, position_m, velocity_m_per_s, angular_velocity_rad_per_s, active, tuple(history))
    law_structure = _native_law_structure(law, implementation)
    targets = kernel_targets() if law_structure is not None and walls else None
    if targets is None:
        return reference_walls_pass(walls, law, *arguments, time_step_s)
    native = NativePass(
        kernel=functools.partial(_call_walls_kernel, targets.walls, walls, law_structure),
        tangent_kernel=functools.partial(_call_walls_kernel, targets.walls_tangents, walls, law_structure),
        reference=functools.partial(_reference_walls_from_parameters, walls, law_structure),
    )
    return _native_pass(native, _parameters(law, time_step_s, position_m.dtype), *arguments)


def _native_law_structure(law: ContactLaw, implementation: ContactImplementation) -> tuple[bool, bool] | None:
    """(linear spring, Coulomb limit on |f_n|) if the native kernels are asked for and implement `law`, else None."""
    check_implementation(implementation)
    parts_known = (
        type(law.spring) in (HystereticSpring, LinearSpring)
        and type(law.adhesion) is LinearAdhesion
        and type(law.dashpot) is NormalDashpot
        and type(law.tangential) is TangentialSpring
    )
    if implementation != "native" or not parts_known or any(jnp.ndim(value) != 0 for value in _law_parameters(law)):
        return None
    return isinstance(law.spring, LinearSpring), law.coulomb_reference == "absolute_normal"


def _parameters(law: ContactLaw, time_step_s: Array | float, dtype: jnp.dtype) -> Array:
    """The kernels' parameter operand (9,): the law's parameters and dt."""
    return jnp.stack([jnp.asarray(value, dtype) for value in (*_law_parameters(law), time_step_s)])


def _law_parameters(law: ContactLaw) -> tuple:
    """The law's parameters in the kernel's order (a linear spring passes its stiffness as k1 = k2, φ_f unused)."""
    if isinstance(law.spring, LinearSpring):
        k1 = k2 = law.spring.stiffness_N_per_m
        plastic_depth_ratio = 0.0
    else:
        k1, k2 = law.spring.plastic_stiffness_N_per_m, law.spring.elastic_stiffness_N_per_m
        plastic_depth_ratio = law.spring.plastic_depth_ratio
    tangential = law.tangential
    return (
        k1,
        k2,
        plastic_depth_ratio,
        law.adhesion.adhesive_stiffness_N_per_m,
        law.dashpot.viscosity_kg_per_s,
        tangential.stiffness_N_per_m,
        tangential.viscosity_kg_per_s,
        tangential.friction_coefficient,
    )


def _law_from_parameters(law_structure: tuple[bool, bool], parameters: Array) -> ContactLaw:
    """The `ContactLaw` whose `_law_parameters` are `parameters[:8]` (inverse of the packing)."""
    linear_spring, absolute_normal = law_structure
    k1, k2, plastic_depth_ratio, kc, gamma_n, kt, gamma_t, mu = (parameters[index] for index in range(8))
    spring = LinearSpring(stiffness_N_per_m=k1) if linear_spring else HystereticSpring(k1, k2, plastic_depth_ratio)
    return ContactLaw(
        spring=spring,
        adhesion=LinearAdhesion(adhesive_stiffness_N_per_m=kc),
        dashpot=NormalDashpot(viscosity_kg_per_s=gamma_n),
        tangential=TangentialSpring(stiffness_N_per_m=kt, viscosity_kg_per_s=gamma_t, friction_coefficient=mu),
        coulomb_reference="absolute_normal" if absolute_normal else "repulsive_part",
    )


def _reference_pair_from_parameters(space: Space, law_structure, parameters: Array, *arguments) -> PairPass:
    *slots, record, recorded = arguments  # `pair_pass`'s arguments, then its record and recorded
    law = _law_from_parameters(law_structure, parameters)
    return reference_pair_pass(space, law, *slots, parameters[8], record, recorded)


def _reference_walls_from_parameters(walls: tuple[Wall, ...], law_structure, parameters: Array, *arguments) -> WallsPass:
    return reference_walls_pass(walls, _law_from_parameters(law_structure, parameters), *arguments, parameters[8])


@dataclasses.dataclass(frozen=True, eq=False)
class NativePass:
    """A native pass's three implementations, each `(parameters, *arguments) -> outputs` (a `PairPass` or a
    `WallsPass`): `kernel`, the native kernel; `tangent_kernel(parameters, *arguments, tangents=directions)`, its
    tangent pass, `directions` the arguments' structure with K = 1 or 2 tangents (K, ...) of each floating one (None
    for the others), giving the pass's structure with the K tangents of each floating output; `reference`, the JAX
    reference (the definition, and the derivatives where the tangent pass does not apply)."""

    kernel: Callable
    tangent_kernel: Callable
    reference: Callable


TANGENTS_PER_PASS = 2
"""The most tangents one tangent pass carries (`with_dual_type` in pair_pass.cc); more take several passes."""


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _native_pass(native: NativePass, parameters: Array, *arguments):
    """`native.kernel(parameters, *arguments)` on CPU, `native.reference(...)` elsewhere (module doc)."""
    return jax.lax.platform_dependent(parameters, *arguments, cpu=native.kernel, default=native.reference)


@_native_pass.defjvp
def _native_pass_jvp(native: NativePass, primals: tuple, tangents: tuple):
    leaves, tree = jax.tree_util.tree_flatten(primals)
    floating = tuple(_is_floating(leaf) for leaf in leaves)
    if any(floating_leaf and leaf.dtype != jnp.float64 for floating_leaf, leaf in zip(floating, leaves)):
        return jax.jvp(native.reference, primals, tangents)  # the tangent pass is float64 only
    outputs = _native_pass(native, *primals)
    tangent_leaves = [tangent for tangent, is_float in zip(jax.tree_util.tree_leaves(tangents), floating) if is_float]
    output_tangents = iter(
        tangent[0]
        for tangent in _tangents_primitive.bind(
            *leaves, *(tangent[None] for tangent in tangent_leaves), native=native, tree=tree, floating=floating
        )
    )
    output_leaves, output_tree = jax.tree_util.tree_flatten(outputs)
    return outputs, output_tree.unflatten(
        [next(output_tangents) if _is_floating(leaf) else np.zeros(leaf.shape, jax.dtypes.float0) for leaf in output_leaves]
    )


def _is_floating(value) -> bool:
    return jnp.issubdtype(value.dtype, jnp.floating)


# The tangents of a native pass: `bind(*leaves, *tangents, native, tree, floating)`, `leaves` the flattened
# (parameters, *arguments) (`tree` their structure, `floating` which are floating), `tangents` one (K, ...) array of K
# tangents per floating leaf; gives one (K, ...) array per floating output of the pass, its K tangents. Linear in the
# tangents: forward mode evaluates it, reverse mode transposes it.
_tangents_primitive = Primitive("pair_pass_tangents")
_tangents_primitive.multiple_results = True
_UNMAPPED = None  # a batching rule's axis of an operand without the batch axis


def _split(arguments: Sequence, floating: tuple[bool, ...]) -> tuple[list, list]:
    return list(arguments[: len(floating)]), list(arguments[len(floating):])


def _reference_tangents(native: NativePass, tree, floating, leaves: list, tangents: list) -> list:
    """The floating outputs' tangents (K, ...) by `jax.jvp` of the reference, one tangent at a time."""
    primals = jax.tree_util.tree_unflatten(tree, leaves)

    def one(*tangent: Array) -> list:
        filled = iter(tangent)
        full = [next(filled) if is_float else np.zeros(leaf.shape, jax.dtypes.float0) for leaf, is_float in zip(leaves, floating)]
        _, output_tangents = jax.jvp(native.reference, primals, jax.tree_util.tree_unflatten(tree, full))
        return [tangent for tangent in jax.tree_util.tree_leaves(output_tangents) if _is_floating(tangent)]

    return jax.vmap(one)(*tangents)


def _kernel_tangents(native: NativePass, tree, floating, leaves: list, tangents: list) -> list:
    """The floating outputs' tangents (K, ...) by the tangent pass, in passes of up to TANGENTS_PER_PASS tangents."""
    count = tangents[0].shape[0]
    primals = jax.tree_util.tree_unflatten(tree, leaves)
    passes = []
    for first in range(0, count, TANGENTS_PER_PASS):
        chunk = iter(tangent if count <= TANGENTS_PER_PASS else tangent[first: first + TANGENTS_PER_PASS] for tangent in tangents)
        directions = jax.tree_util.tree_unflatten(tree, [next(chunk) if is_float else None for is_float in floating])
        outputs = native.tangent_kernel(*primals, tangents=directions)
        passes.append([leaf for leaf in jax.tree_util.tree_leaves(outputs) if _is_floating(leaf)])
    return passes[0] if len(passes) == 1 else [jnp.concatenate(parts, axis=0) for parts in zip(*passes)]


def _platform_tangents(native: NativePass, tree, floating, leaves: list, tangents: list) -> list:
    """The tangents by the tangent pass on CPU, by the reference elsewhere."""
    return jax.lax.platform_dependent(
        leaves, tangents,
        cpu=functools.partial(_kernel_tangents, native, tree, floating),
        default=functools.partial(_reference_tangents, native, tree, floating),
    )


def _tangents_abstract(*arguments, native: NativePass, tree, floating) -> list:
    leaves, tangents = _split(arguments, floating)
    shapes = jax.eval_shape(functools.partial(_reference_tangents, native, tree, floating), leaves, tangents)
    return [jax.core.ShapedArray(shape.shape, shape.dtype) for shape in shapes]


def _tangents_lowering(*arguments, native: NativePass, tree, floating) -> list:
    return _platform_tangents(native, tree, floating, *_split(arguments, floating))


def _tangents_batch(arguments: Sequence, axes: Sequence, *, native: NativePass, tree, floating):
    """Batched tangents only (what `jacfwd` gives): the batch joins the K tangents, one pass carries them; batched
    primals: the tangents of each member (the kernels take batch axes as leading axes)."""
    leaves, tangents = _split(arguments, floating)
    leaf_axes, tangent_axes = _split(axes, floating)
    size = next(argument.shape[axis] for argument, axis in zip(arguments, axes) if axis is not _UNMAPPED)
    if all(axis is _UNMAPPED for axis in leaf_axes):
        merged = []
        for tangent, axis in zip(tangents, tangent_axes):
            batched = jnp.broadcast_to(tangent, (size, *tangent.shape)) if axis is _UNMAPPED else jnp.moveaxis(tangent, axis, 0)
            merged.append(batched.reshape(size * batched.shape[1], *batched.shape[2:]))
        outputs = _tangents_primitive.bind(*leaves, *merged, native=native, tree=tree, floating=floating)
        return [output.reshape(size, -1, *output.shape[1:]) for output in outputs], [0] * len(outputs)
    moved = [
        jnp.broadcast_to(argument, (size, *argument.shape)) if axis is _UNMAPPED else jnp.moveaxis(argument, axis, 0)
        for argument, axis in zip(arguments, axes)
    ]
    each = jax.vmap(lambda *member: _platform_tangents(native, tree, floating, *_split(member, floating)))
    outputs = each(*moved)
    return outputs, [0] * len(outputs)


def _tangents_transpose(cotangents: Sequence, *arguments, native: NativePass, tree, floating):
    """Reverse mode: the transpose of the reference's tangent map at the (known) primals."""
    leaves, tangents = _split(arguments, floating)
    zeros = [jnp.zeros(tangent.aval.shape, tangent.aval.dtype) for tangent in tangents]
    _, transpose = jax.vjp(lambda *tangent: _reference_tangents(native, tree, floating, leaves, list(tangent)), *zeros)
    tangent_cotangents = transpose([ad.instantiate_zeros(cotangent) for cotangent in cotangents])
    return [None] * len(leaves) + [
        cotangent if ad.is_undefined_primal(tangent) else None for cotangent, tangent in zip(tangent_cotangents, tangents)
    ]


_tangents_primitive.def_impl(
    lambda *arguments, **parameters: jax.jit(functools.partial(_tangents_primitive.bind, **parameters))(*arguments)
)
_tangents_primitive.def_abstract_eval(_tangents_abstract)
mlir.register_lowering(_tangents_primitive, mlir.lower_fun(_tangents_lowering, multiple_results=True))
batching.primitive_batchers[_tangents_primitive] = _tangents_batch
ad.primitive_transposes[_tangents_primitive] = _tangents_transpose


def _tangent_shape(shape: jax.ShapeDtypeStruct, tangents: Array) -> jax.ShapeDtypeStruct:
    """The shape of K tangents of a result of `shape` (K, ...), K that of `tangents` (K, ...)."""
    return jax.ShapeDtypeStruct((tangents.shape[0], *shape.shape), shape.dtype)


def _call_pair_kernel(
    target: str,
    space: Space,
    law_structure: tuple[bool, bool],
    parameters: Array,
    radius_m: Array,
    position_m: Array,
    velocity_m_per_s: Array,
    angular_velocity_rad_per_s: Array,
    pairs: Array,
    history: ContactHistory,
    record: Array,
    recorded: SlotRecord,
    tangents: tuple | None = None,
) -> PairPass:
    """The pair kernel, or with `tangents` (the arguments' structure, K tangents (K, ...) of each floating one) its
    tangent pass: the pass's tangents (a `PairPass` of (K, ...) arrays, its branch the pass's own)."""
    dtype = position_m.dtype
    slots = pairs.shape[:-1]
    scalar, vector = jax.ShapeDtypeStruct(slots, dtype), jax.ShapeDtypeStruct((*slots, 3), dtype)
    particle_vector = jax.ShapeDtypeStruct(position_m.shape, dtype)
    largest_shape = jax.ShapeDtypeStruct(slots[:-1], dtype)
    result_shapes = [particle_vector, particle_vector, scalar, scalar, vector, scalar, vector,
                     jax.ShapeDtypeStruct(slots, jnp.int8), largest_shape]
    operands = [
        parameters,
        space_operand(space, dtype),
        pairs.astype(jnp.int32),
        pairs[:, 0] < radius_m.shape[0],
        radius_m.astype(dtype),
        position_m,
        velocity_m_per_s.astype(dtype),
        angular_velocity_rad_per_s.astype(dtype),
        history.max_overlap_m.astype(dtype),
        history.tangential_spring_m.astype(dtype),
        record,
        recorded.overlap_m.astype(dtype),
        recorded.normal_force_N.astype(dtype),
        recorded.tangential_force_N.astype(dtype),
        recorded.branch.astype(jnp.int8),
    ]
    # Written in place: the new history over the old one (operands 8, 9 -> results 5, 6; each tile of
    # slots is read before it is written), so that the step's loop carries it without a copy; the slot
    # record over the recorded one (operands 11-14 -> results 2, 3, 4, 7), kept where not recording.
    aliases = {8: 5, 9: 6, 11: 2, 12: 3, 13: 4, 14: 7}
    attributes = {}
    if tangents is not None:  # operands 15-25 and results 9-16 (pair_pass.cc), aliased as their values
        d_parameters, d_radius, d_position, d_velocity, d_angular_velocity, _, d_history, _, d_recorded = tangents
        operands += [
            d_parameters, jnp.zeros((d_parameters.shape[0], *operands[1].shape), dtype), d_radius.astype(dtype),
            d_position, d_velocity.astype(dtype), d_angular_velocity.astype(dtype),
            d_history.max_overlap_m.astype(dtype), d_history.tangential_spring_m.astype(dtype),
            d_recorded.overlap_m.astype(dtype), d_recorded.normal_force_N.astype(dtype),
            d_recorded.tangential_force_N.astype(dtype),
        ]
        result_shapes += [_tangent_shape(shape, d_parameters) for index, shape in enumerate(result_shapes) if index != 7]
        aliases.update({21: 14, 22: 15, 23: 11, 24: 12, 25: 13})
        attributes["tangent_count"] = d_parameters.shape[0]
    call = jax.ffi.ffi_call(target, tuple(result_shapes), vmap_method="broadcast_all", input_output_aliases=aliases)
    linear_spring, absolute_normal = law_structure
    results = call(
        *operands,
        space_kind=SPACE_KINDS[type(space)],
        linear_spring=int(linear_spring),
        absolute_normal=int(absolute_normal),
        **attributes,
    )
    force, torque, overlap, normal_force, tangential_force, max_overlap, spring, branch, largest = results[:9]
    if tangents is not None:
        force, torque, overlap, normal_force, tangential_force, max_overlap, spring, largest = results[9:]
    return PairPass(
        force_N=force,
        torque_Nm=torque,
        record=SlotRecord(overlap_m=overlap, normal_force_N=normal_force, tangential_force_N=tangential_force, branch=branch),
        history=ContactHistory(max_overlap_m=max_overlap, tangential_spring_m=spring),
        largest_overlap_m=largest,
    )


def _call_walls_kernel(
    target: str,
    walls: tuple[Wall, ...],
    law_structure: tuple[bool, bool],
    parameters: Array,
    radius_m: Array,
    position_m: Array,
    velocity_m_per_s: Array,
    angular_velocity_rad_per_s: Array,
    active: Array,
    history: tuple[ContactHistory, ...],
    tangents: tuple | None = None,
) -> WallsPass:
    """The walls kernel, or with `tangents` its tangent pass (as `_call_pair_kernel`'s)."""
    dtype = position_m.dtype
    count = len(walls)
    scalar, vector = jax.ShapeDtypeStruct(radius_m.shape, dtype), jax.ShapeDtypeStruct(position_m.shape, dtype)
    total = jax.ShapeDtypeStruct((), dtype)
    fixed_shapes = [vector, vector, jax.ShapeDtypeStruct((count, 3), dtype), total, total, total]
    history_shapes = [*[scalar] * count, *[vector] * count]
    fixed = [
        parameters,
        walls_operand(walls, dtype),
        active.astype(bool),
        radius_m.astype(dtype),
        position_m,
        velocity_m_per_s.astype(dtype),
        angular_velocity_rad_per_s.astype(dtype),
    ]

    def history_operands(histories: tuple[ContactHistory, ...]) -> list[Array]:  # W max_overlap, then W springs
        return [*(entry.max_overlap_m.astype(dtype) for entry in histories),
                *(entry.tangential_spring_m.astype(dtype) for entry in histories)]

    # The walls' new histories over the old ones (operands 7 .. 7 + 2W − 1 -> results 6 .. 6 + 2W − 1), as in
    # `_call_pair_kernel`: the step's loop carries them without a copy.
    aliases = {7 + index: 6 + index for index in range(2 * count)}
    operands, result_shapes, attributes = [*fixed, *history_operands(history)], [*fixed_shapes, *history_shapes], {}
    if tangents is not None:  # the remaining operands and results of the walls tangent pass (pair_pass.cc)
        d_parameters, d_radius, d_position, d_velocity, d_angular_velocity, _, d_history = tangents
        operands += [
            d_parameters, jnp.zeros((d_parameters.shape[0], *fixed[1].shape), dtype), d_radius.astype(dtype), d_position,
            d_velocity.astype(dtype), d_angular_velocity.astype(dtype), *history_operands(d_history),
        ]
        result_shapes += [_tangent_shape(shape, d_parameters) for shape in (*fixed_shapes, *history_shapes)]
        aliases.update({13 + 2 * count + index: 12 + 2 * count + index for index in range(2 * count)})
        attributes["tangent_count"] = d_parameters.shape[0]
    call = jax.ffi.ffi_call(target, tuple(result_shapes), vmap_method="broadcast_all", input_output_aliases=aliases)
    linear_spring, absolute_normal = law_structure
    results = call(*operands, linear_spring=int(linear_spring), absolute_normal=int(absolute_normal), **attributes)
    if tangents is not None:
        results = results[6 + 2 * count:]
    force, torque, force_by_wall, moving_moment, resting_moment, largest_overlap, *new_history = results[: 6 + 2 * count]
    return WallsPass(
        force_N=force,
        torque_Nm=torque,
        history=tuple(
            ContactHistory(max_overlap_m=max_overlap, tangential_spring_m=spring)
            for max_overlap, spring in zip(new_history[:count], new_history[count:])
        ),
        force_by_wall_N=force_by_wall,
        moving_moment_Nm=moving_moment,
        resting_moment_Nm=resting_moment,
        largest_overlap_m=largest_overlap,
    )
