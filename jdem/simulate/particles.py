"""Per-particle properties that do not change during a run (spec section 1).

`Particles` is a pytree passed to the step function beside the state, so that
e.g. radii or densities can be differentiated or batched like contact
parameters. Shapes: (N,) unless noted.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

from jdem.pytree import pytree_dataclass
from jdem.simulate.space import rotation_about_z


@pytree_dataclass
class Particles:
    """Attributes:
    radius_m: a (m).
    mass_kg: m (kg).
    inertia_kg_m2: I = 2/5 m a² (kg m²).
    fixed: True for particles fixed to a wall (they move with it and take no forces).
    wall_rotation_rad_per_s: rotation rate about the z axis of a fixed particle's wall (0 = at rest).
    """

    radius_m: Array
    mass_kg: Array
    inertia_kg_m2: Array
    fixed: Array
    wall_rotation_rad_per_s: Array

    @property
    def count(self) -> int:
        return self.radius_m.shape[0]

    @property
    def inverse_mass_per_kg(self) -> Array:
        return jnp.where(self.fixed, 0.0, 1.0 / self.mass_kg)

    @property
    def inverse_inertia(self) -> Array:
        return jnp.where(self.fixed, 0.0, 1.0 / self.inertia_kg_m2)

    def prescribed_kinematics(self, position_m: Array, time_step_s: Array | float) -> tuple[Array, Array, Array]:
        """(position, velocity, angular velocity) after one step, each (N, 3), for fixed particles.

        A fixed particle is rigidly attached to its wall, which rotates about z at
        Ω = `wall_rotation_rad_per_s`: the position is rotated exactly,
        x ← R_z(Ω dt) x (so the distance to the axis is kept to round-off),
        v = Ω ẑ × x, ω = Ω ẑ. Rows of free particles are meaningless.
        """
        rate = self.wall_rotation_rad_per_s
        position = rotation_about_z(position_m, rate * time_step_s)
        velocity = rate[:, None] * jnp.stack(
            [-position[:, 1], position[:, 0], jnp.zeros_like(position[:, 0])], axis=-1
        )
        angular_velocity = jnp.stack([jnp.zeros_like(rate), jnp.zeros_like(rate), rate], axis=-1)
        return position, velocity, angular_velocity


def make_particles(
    radius_m: np.ndarray,
    density_kg_per_m3: float,
    fixed: np.ndarray | None = None,
    wall_rotation_rad_per_s: np.ndarray | None = None,
    dtype: jnp.dtype = jnp.float64,
) -> Particles:
    """Particles of uniform density; by default all free. `dtype`: float type of the properties."""
    radius = jnp.asarray(radius_m, dtype)
    count = radius.shape[0]
    mass = 4.0 / 3.0 * np.pi * radius**3 * density_kg_per_m3
    return Particles(
        radius_m=radius,
        mass_kg=mass,
        inertia_kg_m2=0.4 * mass * radius**2,
        fixed=jnp.zeros(count, bool) if fixed is None else jnp.asarray(fixed, bool),
        wall_rotation_rad_per_s=jnp.asarray(np.zeros(count) if wall_rotation_rad_per_s is None else wall_rotation_rad_per_s, dtype),
    )


def spheres_from_masses(
    radius_m: np.ndarray, mass_kg: np.ndarray, fixed: np.ndarray | None = None, dtype: jnp.dtype = jnp.float64
) -> Particles:
    """Particles of given radii (m) and masses (kg), e.g. a run file's; by default all free.

    The inertia is that of solid spheres, 2/5 m a² (kg m²). The wall rotation is not recorded in
    a run file; analysis does not use it: it is zero (all fixed particles at rest).
    """
    radius = jnp.asarray(radius_m, dtype)
    mass = jnp.asarray(mass_kg, dtype)
    count = radius.shape[0]
    return Particles(
        radius_m=radius,
        mass_kg=mass,
        inertia_kg_m2=0.4 * mass * radius**2,
        fixed=jnp.zeros(count, bool) if fixed is None else jnp.asarray(fixed, bool),
        wall_rotation_rad_per_s=jnp.zeros(count, dtype),
    )


def sample_radii_m(count: int, mean_radius_m: float, min_over_max_radius: float, seed: int) -> np.ndarray:
    """Radii uniform in [a_min, a_max] with mean a0 and a_min/a_max given (spec section 1), reproducible from `seed`."""
    a_max = 2.0 * mean_radius_m / (1.0 + min_over_max_radius)
    rng = np.random.default_rng(seed)
    return rng.uniform(min_over_max_radius * a_max, a_max, size=count)
