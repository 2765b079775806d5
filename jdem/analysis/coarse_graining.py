"""Toroidal (r, z) coarse graining of ring-sector snapshots (spec section 8, paper Sect. 3.2).

The cell is assumed invariant in φ, so every field is an average over the
sector angle Φ and over the snapshots of a time window, on a uniform grid of
toroidal bins in (r, z). Everything here is JAX: jittable, float64, and
differentiable in the positions, velocities, forces and the kernel width
(the calibration differentiates through it). The full write-up, with the
choices and their reasons, is docs/averaging.md.

Kernel. A particle i carries a kernel K_r(r − r_i) K_z(z − z_i), a product of
1D kernels in r and z each integrating to one in dr and dz, and the smoothed
density of a quantity q is n_q(r, z) = (1/(Φ r)) Σ_i q_i K_r K_z. Its integral
over the toroidal volume element Φ r dr dz is Σ_i q_i: the kernel conserves
what it averages. A field value is the average of n_q over a bin,

    Q_b = (1/V_b) Σ_i q_i F_r[i, b] F_z[i, b],      V_b = Φ r_b Δr Δz,

with F[i, b] the fraction of particle i's kernel inside the bin (a difference
of the kernel's CDF at the bin edges) and V_b the exact volume of an annulus
sector (Φ/2 (r_hi² − r_lo²) Δz = Φ r_b Δr Δz, r_b the bin centre). Shapes:
``"bin"`` (the plain bin average: F is 1 in the particle's bin, [lo, hi)) and
``"gaussian"`` (standard deviation w_r in r, w_z in z; not truncated).

Walls and free surface. Without correction the kernel of a particle near a
wall spills out of the cell, so densities (ν, ρ, stress) fall off over a
kernel width at the walls, and at the free surface; ratios of two densities
(v_φ, ω, C, mean overlap and force) are unaffected because both sums lose the
same share. With `CellBounds`, densities are divided by the share of the bin's
kernel-smoothed volume inside the cell, f_b = ∫_cell (r'/r_b) K_r K_z dr' dz'
averaged over the bin (exact in closed form): a uniform material that fills
the cell up to its walls then gives a uniform field right up to the walls, and
a bin partly outside the cell (bin kernel) is normalised by the part of its
volume inside. The free surface is not corrected (`top_m = None`): the
material's own edge is physics, not geometry, and the fields there are the
convolution of the density step with the kernel.

Contacts. Each touching contact (pair slot with both ids < N and δ > 0)
is counted for both particles, at each particle's centre: particle i gets
F = f_n n + f_t with branch l_i = c − x_i = −(a_i − δ/2) n, particle j gets −F
with l_j = c − x_j = (a_j − δ/2) n, where n = (x_i − x_j')/|x_i − x_j'|, x_j'
is j's image nearest to i (`space.image`) and δ the stored overlap. The
contact stress is σ_αβ = −(1/V) Σ f_α l_β, compression positive (the spec's
sign convention; the paper's (1/V) Σ f_α l_β is tension positive when f is
the force on the particle). Components are cylindrical (r, φ, z) in the basis
at each particle's centre; because cylindrical components do not change under
a rotation about z, j's half is taken at j's image in i's frame, so contacts
across the periodic seam need nothing but `space.image`. Fixed (wall)
particles are part of the walls: they carry no mass, volume or velocity into
the fields, and a contact with a fixed particle counts for its free particle
only, as a contact with an analytic wall would (analytic-wall contacts are not
in the contact network and are not included; behind the rough layer of fixed
particles free particles rarely touch the smooth walls).

Mean flow and strain rate. The mean flow in a bin is u = (u_r, ω r, u_z) with
u_r, u_z the mass-weighted means and the angular velocity ω = Σ m r v_φ / Σ m r²
(angular momentum over moment of inertia). The reported v_φ is the mass-
weighted Σ m v_φ / Σ m. Eq. 4 is evaluated as γ̇ = (r/2) |∇_(r,z) ω|, which
equals ½ sqrt((∂v_φ/∂r − v_φ/r)² + (∂v_φ/∂z)²) for v_φ = ω r, and is exactly
zero for a rigid rotation whatever the particles' positions in the bins. The
gradients are finite differences on the grid (central where both neighbours
are occupied, one-sided where one is). The shear-plane orientation is the
angle θ = atan2(∂ω/∂z, ∂ω/∂r) of the velocity-gradient direction ĝ =
(cos θ, 0, sin θ) in the (r, φ, z) basis; the paper's shear-plane normal, the
zero-eigenvalue eigenvector of the strain-rate tensor, is ê_0 = (−sin θ, 0,
cos θ), and the other two eigenvectors are (ĝ ± φ̂)/√2.

Kinetic stress: (1/V) Σ m v'_α v'_β with v' = v − u_i the fluctuation about
the mean flow at the particle, u_i = (u_r, ω r_i, u_z), so the variation of the
mean flow across a bin is not counted as agitation (a rigid rotation has no
kinetic stress).

Time average: sums (numerators and denominators) are accumulated over the
snapshots (`BinSums`, add them with `combine`) and the fields are formed from
the window sums. Ratios are thus weighted by the material each snapshot put in
the bin, the mean flow is the window's, and the kinetic stress includes the
temporal fluctuations about it. Identical snapshots give the fields of one.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.scipy.special import ndtr

from jdem.contact.history import NormalBranch
from jdem.pytree import pytree_dataclass, static_field
from jdem.scenarios.ring_geometry import RingGeometry
from jdem.safe_math import safe_divide, safe_norm
from jdem.simulate.engine import ContactNetwork
from jdem.simulate.particles import Particles
from jdem.simulate.space import Space

KernelShape = Literal["bin", "gaussian"]
KERNEL_SHAPES: tuple[str, ...] = ("bin", "gaussian")
_INVERSE_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class ToroidalGrid:
    """Uniform toroidal bins over a sector (static: a change recompiles).

    Attributes:
        sector_angle_rad: Φ, the sector the snapshots cover (π/2 for the paper's quarter ring).
        radius_range_m: (r_lo, r_hi) of the grid (m).
        height_range_m: (z_lo, z_hi) of the grid (m).
        radial_bins, height_bins: Nr, Nz.
    """

    sector_angle_rad: float
    radius_range_m: tuple[float, float]
    height_range_m: tuple[float, float]
    radial_bins: int
    height_bins: int

    def __post_init__(self) -> None:
        (r_lo, r_hi), (z_lo, z_hi) = self.radius_range_m, self.height_range_m
        if not (r_hi > r_lo >= 0.0 and z_hi > z_lo):
            raise ValueError(f"empty or negative grid range: r {self.radius_range_m}, z {self.height_range_m}")
        if self.radial_bins < 1 or self.height_bins < 1 or not 0.0 < self.sector_angle_rad <= 2.0 * math.pi:
            raise ValueError("a grid needs at least one bin per axis and a sector angle in (0, 2π]")

    @property
    def radial_edges_m(self) -> np.ndarray:
        """(Nr + 1,) bin edges in r (m)."""
        return np.linspace(*self.radius_range_m, self.radial_bins + 1)

    @property
    def height_edges_m(self) -> np.ndarray:
        """(Nz + 1,) bin edges in z (m)."""
        return np.linspace(*self.height_range_m, self.height_bins + 1)

    @property
    def radius_m(self) -> np.ndarray:
        """(Nr,) bin centres in r (m)."""
        edges = self.radial_edges_m
        return 0.5 * (edges[1:] + edges[:-1])

    @property
    def height_m(self) -> np.ndarray:
        """(Nz,) bin centres in z (m)."""
        edges = self.height_edges_m
        return 0.5 * (edges[1:] + edges[:-1])

    @property
    def radial_spacing_m(self) -> float:
        return (self.radius_range_m[1] - self.radius_range_m[0]) / self.radial_bins

    @property
    def height_spacing_m(self) -> float:
        return (self.height_range_m[1] - self.height_range_m[0]) / self.height_bins

    @property
    def volume_m3(self) -> np.ndarray:
        """(Nr, Nz) exact bin volumes Φ r_b Δr Δz (m³)."""
        ring = self.sector_angle_rad * self.radius_m * self.radial_spacing_m * self.height_spacing_m
        return np.broadcast_to(ring[:, None], (self.radial_bins, self.height_bins))


@dataclasses.dataclass(frozen=True)
class CellBounds:
    """The walls that bound the material, for the kernel's wall correction (m).

    The cell is inner_radius_m ≤ r ≤ outer_radius_m, bottom_m ≤ z ≤ top_m;
    `top_m = None` is a free surface (no correction at the top).
    """

    inner_radius_m: float
    outer_radius_m: float
    bottom_m: float
    top_m: float | None = None


@pytree_dataclass
class Kernel:
    """A product kernel K_r(r) K_z(z) of two 1D kernels of the same shape.

    Attributes:
        shape: "bin" (plain bin average; the widths are not used) or "gaussian".
        radial_width_m, height_width_m: the Gaussian's standard deviations w_r, w_z (m), > 0.
    """

    shape: KernelShape = static_field()
    radial_width_m: Array | float = 0.0
    height_width_m: Array | float = 0.0

    def __post_init__(self) -> None:
        if self.shape not in KERNEL_SHAPES:
            raise ValueError(f"kernel shape {self.shape!r} is not one of {KERNEL_SHAPES}")

    @staticmethod
    def bin() -> "Kernel":
        return Kernel("bin")

    @staticmethod
    def gaussian(width_m: Array | float, height_width_m: Array | float | None = None) -> "Kernel":
        """Gaussian of standard deviation `width_m` in r and `height_width_m` (default the same) in z."""
        return Kernel("gaussian", width_m, width_m if height_width_m is None else height_width_m)

    def cdf(self, s: Array, width: Array | float) -> Array:
        """∫_{−∞}^{s} K: the share of a kernel centred at 0 below s (dimensionless)."""
        if self.shape == "bin":
            return (s > 0.0).astype(s.dtype)
        return ndtr(s / width)

    def first_integral(self, s: Array, width: Array | float) -> Array:
        """∫_{−∞}^{s} cdf (m)."""
        if self.shape == "bin":
            return jnp.maximum(s, 0.0)
        u = s / width
        return width * (u * ndtr(u) + _INVERSE_SQRT_2PI * jnp.exp(-0.5 * u * u))

    def second_integral(self, s: Array, width: Array | float) -> Array:
        """∫_{−∞}^{s} first_integral (m²)."""
        if self.shape == "bin":
            return 0.5 * jnp.maximum(s, 0.0) ** 2
        u = s / width
        return width**2 * (0.5 * (u * u + 1.0) * ndtr(u) + 0.5 * _INVERSE_SQRT_2PI * u * jnp.exp(-0.5 * u * u))


@pytree_dataclass
class Frame:
    """One snapshot, padded to fixed shapes; N particles, C contact slots (leading axes allowed for series).

    The contacts are the engine's `ContactNetwork` (one per step, all C pair slots) or one made
    by `make_frame` from a run file's touching contacts; only `pairs`, `overlap_m`,
    `normal_force_N` and `tangential_force_N` are used here.

    Attributes:
        position_m: (N, 3) centres (m), in the primary cell of the space.
        velocity_m_per_s: (N, 3) (m/s).
        contacts: the contact network, C slots: pairs (C, 2) int32 particle ids (slots with an
            id ≥ N are empty), overlap_m (C,) δ (m; only slots with δ > 0 count), normal_force_N
            (C,) f_n (N, repulsive positive), tangential_force_N (C, 3) f_t on the first particle
            (N, in its frame), branch (C,) int8 `NormalBranch`, max_overlap_m (C,) δ_max (m).
    """

    position_m: Array
    velocity_m_per_s: Array
    contacts: ContactNetwork


def make_frame(
    position_m: np.ndarray,
    velocity_m_per_s: np.ndarray,
    pairs: np.ndarray,
    overlap_m: np.ndarray,
    normal_force_N: np.ndarray,
    tangential_force_N: np.ndarray,
    contact_capacity: int | None = None,
    branch: np.ndarray | None = None,
    max_overlap_m: np.ndarray | None = None,
) -> Frame:
    """A `Frame` from host arrays, N particles and K contacts, padded to `contact_capacity` slots (default K).

    Args:
        position_m: (N, 3) (m).
        velocity_m_per_s: (N, 3) (m/s).
        pairs: (K, 2) particle ids; overlap_m (K,) δ (m); normal_force_N (K,) f_n (N);
            tangential_force_N (K, 3) f_t on the first particle (N), e.g. a run file's `Contacts`.
        contact_capacity: C ≥ K slots; a fixed capacity across the snapshots of a window keeps
            one compiled shape. Empty slots have the pair (N, N), δ = 0 and zero forces.
        branch: (K,) `jdem.contact.history.NormalBranch` codes (default `NO_CONTACT`: not known;
            the coarse graining does not use it). Empty slots are `NO_CONTACT`.
        max_overlap_m: (K,) δ_max (m), default 0 (not used by the coarse graining). Empty slots 0.
    """
    count = position_m.shape[0]
    rows = pairs.shape[0]
    capacity = rows if contact_capacity is None else contact_capacity
    if capacity < rows:
        raise ValueError(f"{rows} contacts do not fit a capacity of {capacity}")
    pad = capacity - rows

    def padded(values: np.ndarray, fill: float | int) -> np.ndarray:
        return np.concatenate([values, np.full((pad,) + values.shape[1:], fill, values.dtype)])

    no_contact = int(NormalBranch.NO_CONTACT)
    branch = np.full(rows, no_contact, np.int8) if branch is None else np.asarray(branch, np.int8)
    max_overlap = np.zeros(rows) if max_overlap_m is None else np.asarray(max_overlap_m, np.float64)
    contacts = ContactNetwork(
        pairs=jnp.asarray(padded(np.asarray(pairs, np.int32), count)),
        overlap_m=jnp.asarray(padded(np.asarray(overlap_m, np.float64), 0.0)),
        normal_force_N=jnp.asarray(padded(np.asarray(normal_force_N, np.float64), 0.0)),
        tangential_force_N=jnp.asarray(padded(np.asarray(tangential_force_N, np.float64), 0.0)),
        branch=jnp.asarray(padded(branch, no_contact)),
        max_overlap_m=jnp.asarray(padded(max_overlap, 0.0)),
    )
    return Frame(
        position_m=jnp.asarray(position_m, jnp.float64),
        velocity_m_per_s=jnp.asarray(velocity_m_per_s, jnp.float64),
        contacts=contacts,
    )


def stack_frames(frames: Sequence[Frame]) -> Frame:
    """Frames of equal shapes stacked along a new leading (time) axis: T frames give (T, N, 3), (T, C, 2), ..."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *frames)


@pytree_dataclass
class BinSums:
    """Kernel-weighted sums per bin over the particles and the snapshots; shapes (Nr, Nz, ...).

    Each entry is Σ_snapshots Σ_i F_r[i, b] F_z[i, b] q_i over free particles, for q:

    Attributes:
        snapshot_count: () number of snapshots summed.
        particle_count: 1.
        mass_kg: m.
        solid_volume_m3: 4/3 π a³.
        mass_radius_kg_m: m r.
        mass_radius_squared_kg_m2: m r².
        momentum_kg_m_per_s: (3,) m v (cylindrical).
        radial_momentum_kg_m2_per_s: (3,) m r v (cylindrical; its φ entry is the angular momentum).
        velocity_flux_kg_m2_per_s2: (3, 3) m v v (cylindrical).
        contact_count: contacts of the particle.
        overlap_sum_m: Σ_c δ over the particle's contacts.
        normal_force_sum_N: Σ_c f_n over the particle's contacts.
        contact_normal_moment_N_m: (3, 3) −Σ_c (f_n n) ⊗ l (cylindrical, compression positive).
        contact_tangential_moment_N_m: (3, 3) −Σ_c f_t ⊗ l (cylindrical).
    """

    snapshot_count: Array
    particle_count: Array
    mass_kg: Array
    solid_volume_m3: Array
    mass_radius_kg_m: Array
    mass_radius_squared_kg_m2: Array
    momentum_kg_m_per_s: Array
    radial_momentum_kg_m2_per_s: Array
    velocity_flux_kg_m2_per_s2: Array
    contact_count: Array
    overlap_sum_m: Array
    normal_force_sum_N: Array
    contact_normal_moment_N_m: Array
    contact_tangential_moment_N_m: Array


def combine(first: BinSums, second: BinSums) -> BinSums:
    """The sums of two sets of snapshots (e.g. streamed from a run file one at a time)."""
    return jax.tree.map(jnp.add, first, second)


def combine_all(sums: Sequence[BinSums]) -> BinSums:
    """The sums of one or more sets of snapshots (e.g. consecutive windows), added in order."""
    return functools.reduce(combine, sums)


@pytree_dataclass
class StressInvariants:
    """Scalar measures of a stress tensor σ (Pa), shapes (...,); S = (σ + σᵀ)/2 is the symmetric part.

    Attributes:
        pressure_Pa: p = tr σ / 3.
        shear_stress_Pa: |τ| = sqrt(S_rφ² + S_zφ²).
        deviatoric_stress_Pa: q = (σ_max − σ_min)/2 from the eigenvalues of S.
        deviatoric_invariant_Pa: σ_D = sqrt(½ s_ij s_ij) = sqrt(J2), s = S − p I the deviator.
    """

    pressure_Pa: Array
    shear_stress_Pa: Array
    deviatoric_stress_Pa: Array
    deviatoric_invariant_Pa: Array


def stress_invariants(stress_Pa: Array) -> StressInvariants:
    """p, |τ|, q and σ_D of stress tensors (..., 3, 3) in cylindrical (r, φ, z) components (Pa).

    For a simple-shear state coaxial with the strain rate, σ = p I + τ (φ̂ ĝ + ĝ φ̂) with
    ĝ in the r–z plane (intermediate eigenvalue p = (σ_max + σ_min)/2), all three are
    equal: |τ| = q = σ_D = τ (paper Sect. 1.2).
    """
    symmetric = 0.5 * (stress_Pa + jnp.swapaxes(stress_Pa, -1, -2))
    pressure = jnp.trace(symmetric, axis1=-2, axis2=-1) / 3.0
    shear = safe_norm(jnp.stack([symmetric[..., 0, 1], symmetric[..., 2, 1]], axis=-1))
    eigenvalues = jnp.linalg.eigvalsh(symmetric)
    deviator = symmetric - pressure[..., None, None] * jnp.eye(3, dtype=stress_Pa.dtype)
    invariant = safe_norm(deviator.reshape(deviator.shape[:-2] + (9,))) / math.sqrt(2.0)
    return StressInvariants(
        pressure_Pa=pressure,
        shear_stress_Pa=shear,
        deviatoric_stress_Pa=0.5 * (eigenvalues[..., -1] - eigenvalues[..., 0]),
        deviatoric_invariant_Pa=invariant,
    )


@pytree_dataclass
class ToroidalFields:
    """Coarse-grained fields on an (Nr, Nz) grid; tensors are (Nr, Nz, 3, 3) in (r, φ, z) components.

    Attributes:
        radius_m: (Nr,) bin centres r (m).
        height_m: (Nz,) bin centres z (m).
        snapshot_count: () snapshots averaged.
        inside_fraction: share of each bin's smoothed volume inside the cell (1 without `CellBounds`).
        occupied: bool, volume fraction above the occupancy threshold.
        volume_fraction: ν.
        bulk_density_kg_per_m3: ρ_bulk = mass per volume.
        coordination_number: C, contacts per free particle.
        mean_overlap_m: mean δ of the contacts.
        mean_normal_force_N: mean f_n of the contacts.
        velocity_m_per_s: (Nr, Nz, 3) mass-weighted mean (v_r, v_φ, v_z).
        angular_velocity_rad_per_s: ω = Σ m r v_φ / Σ m r².
        strain_rate_per_s: γ̇ of Eq. 4 (0 where not `strain_rate_valid`).
        shear_plane_angle_rad: θ of the velocity-gradient direction (cos θ r̂ + sin θ ẑ).
        strain_rate_valid: occupied, with an occupied neighbour in r and in z.
        stress_contact_normal_Pa: contact stress from the normal forces.
        stress_contact_tangential_Pa: contact stress from the tangential forces.
        stress_kinetic_Pa: kinetic stress about the mean flow.
        stress_Pa: the total (normal + kinetic, + tangential unless excluded).
        pressure_Pa, shear_stress_Pa, deviatoric_stress_Pa, deviatoric_invariant_Pa:
            `StressInvariants` of `stress_Pa`.
    """

    radius_m: Array
    height_m: Array
    snapshot_count: Array
    inside_fraction: Array
    occupied: Array
    volume_fraction: Array
    bulk_density_kg_per_m3: Array
    coordination_number: Array
    mean_overlap_m: Array
    mean_normal_force_N: Array
    velocity_m_per_s: Array
    angular_velocity_rad_per_s: Array
    strain_rate_per_s: Array
    shear_plane_angle_rad: Array
    strain_rate_valid: Array
    stress_contact_normal_Pa: Array
    stress_contact_tangential_Pa: Array
    stress_kinetic_Pa: Array
    stress_Pa: Array
    pressure_Pa: Array
    shear_stress_Pa: Array
    deviatoric_stress_Pa: Array
    deviatoric_invariant_Pa: Array


def _cylindrical_basis(position_m: Array) -> Array:
    """(..., 3, 3) rows r̂, φ̂, ẑ at each position (r̂ = x̂ on the axis)."""
    x, y = position_m[..., 0], position_m[..., 1]
    radius = safe_norm(position_m[..., :2])
    cos = safe_divide(x, radius, 1.0)
    sin = safe_divide(y, radius, 0.0)
    zero, one = jnp.zeros_like(x), jnp.ones_like(x)
    return jnp.stack(
        [jnp.stack([cos, sin, zero], -1), jnp.stack([-sin, cos, zero], -1), jnp.stack([zero, zero, one], -1)], -2
    )


def _to_cylindrical(basis: Array, vectors: Array) -> Array:
    return jnp.einsum("...ab,...b->...a", basis, vectors)


def kernel_fractions(kernel: Kernel, edges_m: Array, coordinate_m: Array, width_m: Array | float) -> Array:
    """(N, B) share of each particle's 1D kernel in each of B bins between `edges_m` (B + 1,).

    Rows sum to one when the grid holds the whole kernel (a Gaussian to well beyond its width).
    """
    cdf = kernel.cdf(edges_m[None, :] - coordinate_m[:, None], width_m)
    return cdf[:, 1:] - cdf[:, :-1]


def _kernel_sums(
    grid: ToroidalGrid, kernel: Kernel, radius_m: Array, height_m: Array, values: Array, chunk_size: int
) -> Array:
    """Σ_i F_r[i, :] F_z[i, :] values[i, k] → (Nr, Nz, K), over particle chunks of `chunk_size`."""
    count = values.shape[0]
    chunk = min(chunk_size, count)
    chunks = -(-count // chunk)
    pad = chunks * chunk - count
    radial_edges = jnp.asarray(grid.radial_edges_m, values.dtype)  # the sums in the values' float type
    height_edges = jnp.asarray(grid.height_edges_m, values.dtype)

    def chunked(array: Array) -> Array:
        padding = ((0, pad),) + ((0, 0),) * (array.ndim - 1)
        return jnp.pad(array, padding).reshape((chunks, chunk) + array.shape[1:])

    def add_chunk(total: Array, part: tuple[Array, Array, Array]) -> tuple[Array, None]:
        radius, height, value = part
        radial = kernel_fractions(kernel, radial_edges, radius, kernel.radial_width_m)
        vertical = kernel_fractions(kernel, height_edges, height, kernel.height_width_m)
        return total + jnp.einsum("nr,nz,nk->rzk", radial, vertical, value), None

    total = jnp.zeros((grid.radial_bins, grid.height_bins, values.shape[1]), values.dtype)
    total, _ = jax.lax.scan(add_chunk, total, (chunked(radius_m), chunked(height_m), chunked(values)))
    return total


Layout = tuple[tuple[str, tuple[int, ...]], ...]


def _pack(quantities: dict[str, Array]) -> tuple[Array, Layout]:
    """Arrays (R, ...) side by side as one (R, K) array, and the layout that undoes it."""
    rows = next(iter(quantities.values())).shape[0]
    layout = tuple((name, tuple(value.shape[1:])) for name, value in quantities.items())
    return jnp.concatenate([value.reshape(rows, -1) for value in quantities.values()], axis=1), layout


def _unpack(packed: Array, layout: Layout) -> dict[str, Array]:
    """The inverse of `_pack` on (..., K), keeping the leading axes."""
    quantities, start = {}, 0
    for name, shape in layout:
        size = math.prod(shape)
        quantities[name] = packed[..., start : start + size].reshape(packed.shape[:-1] + shape)
        start += size
    return quantities


def _contact_quantities(space: Space, particles: Particles, frame: Frame) -> dict[str, Array]:
    """Per-particle sums over its touching contacts: count, Σ δ, Σ f_n (N,), force moments (N, 3, 3).

    Rows of fixed particles are filled too; `frame_sums` drops them with the other quantities.
    """
    count = particles.radius_m.shape[0]
    contacts = frame.contacts
    first, second = contacts.pairs[:, 0], contacts.pairs[:, 1]
    overlap = contacts.overlap_m
    touching = (first < count) & (second < count) & (overlap > 0.0)
    i, j = jnp.minimum(first, count - 1), jnp.minimum(second, count - 1)
    position_i = frame.position_m[i]
    image_j, _ = space.image(position_i, frame.position_m[j])
    separation = position_i - image_j
    normal = safe_divide(separation, safe_norm(separation)[:, None])
    branch_i = -(particles.radius_m[i] - 0.5 * overlap)[:, None] * normal
    branch_j = (particles.radius_m[j] - 0.5 * overlap)[:, None] * normal
    normal_force = contacts.normal_force_N[:, None] * normal

    def half(basis: Array, sign: float, branch: Array) -> dict[str, Array]:
        def moment(force: Array) -> Array:
            return -jnp.einsum("ca,cb->cab", _to_cylindrical(basis, force), _to_cylindrical(basis, branch))

        return {
            "contact_count": jnp.ones_like(overlap),
            "overlap_sum_m": overlap,
            "normal_force_sum_N": contacts.normal_force_N,
            "contact_normal_moment_N_m": moment(sign * normal_force),
            "contact_tangential_moment_N_m": moment(sign * contacts.tangential_force_N),
        }

    packed_i, layout = _pack(half(_cylindrical_basis(position_i), 1.0, branch_i))
    packed_j, _ = _pack(half(_cylindrical_basis(image_j), -1.0, branch_j))
    total = jnp.zeros((count, packed_i.shape[1]), packed_i.dtype)
    total = total.at[first].add(jnp.where(touching[:, None], packed_i, 0.0), mode="drop")
    total = total.at[second].add(jnp.where(touching[:, None], packed_j, 0.0), mode="drop")
    return _unpack(total, layout)


def _particle_quantities(particles: Particles, frame: Frame) -> dict[str, Array]:
    """Per-particle q of `BinSums` from the motion: (N,), (N, 3) or (N, 3, 3)."""
    position = frame.position_m
    radius = safe_norm(position[:, :2])
    velocity = _to_cylindrical(_cylindrical_basis(position), frame.velocity_m_per_s)
    mass = particles.mass_kg
    return {
        "particle_count": jnp.ones_like(mass),
        "mass_kg": mass,
        "solid_volume_m3": 4.0 / 3.0 * math.pi * particles.radius_m**3,
        "mass_radius_kg_m": mass * radius,
        "mass_radius_squared_kg_m2": mass * radius**2,
        "momentum_kg_m_per_s": mass[:, None] * velocity,
        "radial_momentum_kg_m2_per_s": (mass * radius)[:, None] * velocity,
        "velocity_flux_kg_m2_per_s2": mass[:, None, None] * velocity[:, :, None] * velocity[:, None, :],
    }


@functools.partial(jax.jit, static_argnames=("grid", "space", "chunk_size"))
def frame_sums(
    frame: Frame, particles: Particles, grid: ToroidalGrid, kernel: Kernel, space: Space, chunk_size: int = 4096
) -> BinSums:
    """`BinSums` of one snapshot.

    Args:
        frame: one snapshot (no leading axis).
        particles: the N particles; only `radius_m`, `mass_kg` and `fixed` are used (fixed
            particles are walls: `~particles.fixed` selects those that count).
        grid: the bins.
        kernel: the kernel.
        space: the run's `jdem.simulate.space` space; only `space.image` is used (seam contacts).
        chunk_size: particles per kernel-sum chunk (memory ~ chunk_size · Nz · 40 floats).
    """
    packed, layout = _pack(_particle_quantities(particles, frame) | _contact_quantities(space, particles, frame))
    # the barrier keeps XLA from fusing the per-particle algebra into the kernel sum (halves the compile time)
    packed = jax.lax.optimization_barrier(jnp.where(~particles.fixed[:, None], packed, 0.0))
    radius = safe_norm(frame.position_m[:, :2])
    sums = _kernel_sums(grid, kernel, radius, frame.position_m[:, 2], packed, chunk_size)
    return BinSums(snapshot_count=jnp.asarray(1.0, sums.dtype), **_unpack(sums, layout))


@functools.partial(jax.jit, static_argnames=("grid", "space", "chunk_size"))
def series_sums(
    frames: Frame, particles: Particles, grid: ToroidalGrid, kernel: Kernel, space: Space, chunk_size: int = 4096
) -> BinSums:
    """`BinSums` of T snapshots stacked along a leading axis of every `Frame` leaf (see `frame_sums`)."""

    def one(frame: Frame) -> BinSums:
        return frame_sums(frame, particles, grid, kernel, space, chunk_size)

    def add(total: BinSums, frame: Frame) -> tuple[BinSums, None]:
        return combine(total, one(frame)), None

    shapes = jax.eval_shape(one, jax.tree.map(lambda leaf: leaf[0], frames))
    zeros = jax.tree.map(lambda shape: jnp.zeros(shape.shape, shape.dtype), shapes)
    total, _ = jax.lax.scan(add, zeros, frames)
    return total


def inside_fraction(grid: ToroidalGrid, kernel: Kernel, bounds: CellBounds) -> Array:
    """(Nr, Nz) share f_b of each bin's kernel-smoothed volume that lies inside the cell.

    f_b = f_r f_z, f_r = ∫_bin dr ∫_{Ri}^{Ro} r' K_r(r − r') dr' / (r_b Δr),
    f_z = ∫_bin dz ∫_{bottom}^{top} K_z(z − z') dz' / Δz, in closed form from the
    kernel's CDF integrals; 1 for a bin whose kernel lies inside the cell.
    """
    width_r, width_z = kernel.radial_width_m, kernel.height_width_m
    edges_r, edges_z = jnp.asarray(grid.radial_edges_m), jnp.asarray(grid.height_edges_m)
    inner, outer = bounds.inner_radius_m, bounds.outer_radius_m

    def moment_integral(s: Array) -> Array:  # ∫ t cdf(t) dt = t F1(t) − F2(t)
        return s * kernel.first_integral(s, width_r) - kernel.second_integral(s, width_r)

    def radial_mass(edge: Array) -> Array:  # ∫_{Ri}^{Ro} r' F(edge − r') dr'
        return edge * (kernel.first_integral(edge - inner, width_r) - kernel.first_integral(edge - outer, width_r)) - (
            moment_integral(edge - inner) - moment_integral(edge - outer)
        )

    def vertical_mass(edge: Array) -> Array:  # ∫_{bottom}^{top} F(edge − z') dz'
        below_top = 0.0 if bounds.top_m is None else kernel.first_integral(edge - bounds.top_m, width_z)
        return kernel.first_integral(edge - bounds.bottom_m, width_z) - below_top

    radial = jnp.diff(radial_mass(edges_r)) / (jnp.asarray(grid.radius_m) * grid.radial_spacing_m)
    vertical = jnp.diff(vertical_mass(edges_z)) / grid.height_spacing_m
    return radial[:, None] * vertical[None, :]


def _derivative(values: Array, occupied: Array, spacing: float, axis: int) -> tuple[Array, Array]:
    """Finite difference of `values` along `axis` using occupied bins only; and where it exists."""
    values = jnp.moveaxis(values, axis, 0)
    occupied = jnp.moveaxis(occupied, axis, 0)
    padded_values = jnp.pad(values, ((1, 1), (0, 0)), mode="edge")
    padded_occupied = jnp.pad(occupied, ((1, 1), (0, 0)))
    ahead, behind = padded_values[2:], padded_values[:-2]
    has_ahead, has_behind = occupied & padded_occupied[2:], occupied & padded_occupied[:-2]
    derivative = jnp.where(
        has_ahead & has_behind,
        (ahead - behind) / (2.0 * spacing),
        jnp.where(has_ahead, (ahead - values) / spacing, jnp.where(has_behind, (values - behind) / spacing, 0.0)),
    )
    return jnp.moveaxis(derivative, 0, axis), jnp.moveaxis(has_ahead | has_behind, 0, axis)


def strain_rate(
    angular_velocity_rad_per_s: Array, occupied: Array, grid: ToroidalGrid
) -> tuple[Array, Array, Array]:
    """γ̇ = (r/2) |∇ω| (Eq. 4 for v_φ = ω r), the angle θ = atan2(∂ω/∂z, ∂ω/∂r), and where they exist.

    Args:
        angular_velocity_rad_per_s: (Nr, Nz) ω on the grid.
        occupied: (Nr, Nz) bool, bins with material (the others are skipped by the differences).
        grid: the grid (uniform spacings, centres r_b).
    Returns:
        γ̇ (1/s), θ (rad), valid (bool), each (Nr, Nz); γ̇ = θ = 0 where not valid.
    """
    radial, radial_valid = _derivative(angular_velocity_rad_per_s, occupied, grid.radial_spacing_m, 0)
    vertical, vertical_valid = _derivative(angular_velocity_rad_per_s, occupied, grid.height_spacing_m, 1)
    valid = radial_valid & vertical_valid
    radial, vertical = jnp.where(valid, radial, 0.0), jnp.where(valid, vertical, 0.0)
    gradient = jnp.stack([radial, vertical], axis=-1)
    rate = 0.5 * jnp.asarray(grid.radius_m)[:, None] * safe_norm(gradient)
    flat = (radial == 0.0) & (vertical == 0.0)
    angle = jnp.where(flat, 0.0, jnp.arctan2(vertical, jnp.where(flat, 1.0, radial)))
    return rate, angle, valid


def _kinetic_moment(sums: BinSums) -> tuple[Array, Array]:
    """Σ m v'v' about the mean flow u_i = (u_r, ω r_i, u_z), (Nr, Nz, 3, 3); and ω (Nr, Nz).

    With d_i = (1, r_i, 1) and u = (u_r, ω, u_z): Σ m (v − d∘u)(v − d∘u)ᵀ =
    Σ m v vᵀ − X diag(u) − (X diag(u))ᵀ + (u uᵀ) ∘ Y, X_αβ = Σ m v_α d_β, Y_αβ = Σ m d_α d_β.
    """
    mass, first, second = sums.mass_kg, sums.mass_radius_kg_m, sums.mass_radius_squared_kg_m2
    momentum, radial_momentum = sums.momentum_kg_m_per_s, sums.radial_momentum_kg_m2_per_s
    omega = safe_divide(radial_momentum[..., 1], second)
    mean = jnp.stack(
        [safe_divide(momentum[..., 0], mass), omega, safe_divide(momentum[..., 2], mass)], axis=-1
    )
    cross = jnp.stack([momentum, radial_momentum, momentum], axis=-1)  # X[..., α, β]
    inertia = jnp.stack(
        [jnp.stack([mass, first, mass], -1), jnp.stack([first, second, first], -1), jnp.stack([mass, first, mass], -1)],
        -2,
    )
    weighted = cross * mean[..., None, :]
    outer = mean[..., :, None] * mean[..., None, :]
    moment = sums.velocity_flux_kg_m2_per_s2 - weighted - jnp.swapaxes(weighted, -1, -2) + outer * inertia
    return moment, omega


@functools.partial(jax.jit, static_argnames=("grid", "bounds", "include_tangential", "occupied_volume_fraction"))
def fields_from_sums(
    sums: BinSums,
    grid: ToroidalGrid,
    kernel: Kernel,
    bounds: CellBounds | None = None,
    include_tangential: bool = True,
    occupied_volume_fraction: float = 0.01,
) -> ToroidalFields:
    """The fields of a window from its sums.

    Args:
        sums: `BinSums` of the window (from `series_sums`, or `frame_sums` combined).
        grid: the bins the sums were made with.
        kernel: the kernel the sums were made with.
        bounds: the cell's walls for the wall correction (None: no correction).
        include_tangential: whether `stress_Pa` includes the tangential contact forces (the
            paper leaves them out, Sect. 3.2; both parts are always stored).
        occupied_volume_fraction: bins with ν at or below this are empty for the strain rate.
    """
    bins = (grid.radial_bins, grid.height_bins)
    fraction = jnp.ones(bins) if bounds is None else inside_fraction(grid, kernel, bounds)
    volume = jnp.asarray(grid.volume_m3) * fraction * sums.snapshot_count

    def density(total: Array) -> Array:
        return safe_divide(total, volume.reshape(volume.shape + (1,) * (total.ndim - 2)))

    volume_fraction = density(sums.solid_volume_m3)
    occupied = volume_fraction > occupied_volume_fraction
    kinetic_moment, omega = _kinetic_moment(sums)
    rate, angle, valid = strain_rate(omega, occupied, grid)
    normal, tangential, kinetic = (
        density(sums.contact_normal_moment_N_m),
        density(sums.contact_tangential_moment_N_m),
        density(kinetic_moment),
    )
    stress = normal + kinetic + (tangential if include_tangential else 0.0)
    invariants = stress_invariants(stress)
    return ToroidalFields(
        radius_m=jnp.asarray(grid.radius_m),
        height_m=jnp.asarray(grid.height_m),
        snapshot_count=sums.snapshot_count,
        inside_fraction=fraction,
        occupied=occupied,
        volume_fraction=volume_fraction,
        bulk_density_kg_per_m3=density(sums.mass_kg),
        coordination_number=safe_divide(sums.contact_count, sums.particle_count),
        mean_overlap_m=safe_divide(sums.overlap_sum_m, sums.contact_count),
        mean_normal_force_N=safe_divide(sums.normal_force_sum_N, sums.contact_count),
        velocity_m_per_s=safe_divide(sums.momentum_kg_m_per_s, sums.mass_kg[..., None]),
        angular_velocity_rad_per_s=omega,
        strain_rate_per_s=rate,
        shear_plane_angle_rad=angle,
        strain_rate_valid=valid,
        stress_contact_normal_Pa=normal,
        stress_contact_tangential_Pa=tangential,
        stress_kinetic_Pa=kinetic,
        stress_Pa=stress,
        pressure_Pa=invariants.pressure_Pa,
        shear_stress_Pa=invariants.shear_stress_Pa,
        deviatoric_stress_Pa=invariants.deviatoric_stress_Pa,
        deviatoric_invariant_Pa=invariants.deviatoric_invariant_Pa,
    )


def coarse_grain(
    frames: Frame,
    particles: Particles,
    grid: ToroidalGrid,
    kernel: Kernel,
    space: Space,
    bounds: CellBounds | None = None,
    include_tangential: bool = True,
    occupied_volume_fraction: float = 0.01,
    chunk_size: int = 4096,
) -> ToroidalFields:
    """Fields averaged over T snapshots stacked along the leading axis of `frames`.

    `series_sums` then `fields_from_sums`; see those for the arguments.
    """
    sums = series_sums(frames, particles, grid, kernel, space, chunk_size)
    return fields_from_sums(sums, grid, kernel, bounds, include_tangential, occupied_volume_fraction)


# --------------------------------------------------------------------------- the ring cell's default grid


def square_bins_grid(geometry: RingGeometry, top_m: float, size_m: float) -> ToroidalGrid:
    """Bins of `size_m` in z (and the nearest whole number of bins in r) over Ri ≤ r ≤ Ro, 0 ≤ z ≤ the first
    bin edge at or above `top_m` (m)."""
    inner, outer = geometry.inner_radius_m, geometry.outer_radius_m
    height_bins = math.ceil(top_m / size_m)
    radial_bins = max(1, round((outer - inner) / size_m))
    return ToroidalGrid(geometry.sector_angle_rad, (inner, outer), (0.0, height_bins * size_m), radial_bins, height_bins)


def cell_bounds(geometry: RingGeometry) -> CellBounds:
    """The walls of a ring cell as the bounds of its fields: the cylinders Ri, Ro and the bottom z = 0."""
    return CellBounds(geometry.inner_radius_m, geometry.outer_radius_m, 0.0)
