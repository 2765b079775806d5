"""The contact law: normal spring, adhesion, normal dashpot and tangential spring composed.

`ContactLaw.evaluate` is a pure function of one contact (or a batch of
contacts, any leading axes): it is jittable, vmappable and differentiable in
every parameter (all parameters are pytree leaves; `jax.grad` with respect to a
`ContactLaw` returns a `ContactLaw` of gradients).

Coulomb reference (spec section 4), a static choice:
- ``"repulsive_part"`` (default, Luding 2008): f_C = μ · max(f_n + kc δ, 0), friction
  measured against the repulsive part of the normal force;
- ``"absolute_normal"`` (MercuryDPM): f_C = μ · |f_n|.
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
from jax import Array

from jdem.contact.adhesion import LinearAdhesion
from jdem.contact.history import ContactHistory, ContactKinematics, NormalBranch
from jdem.contact.normal import HystereticSpring, LinearSpring, NormalDashpot
from jdem.contact.tangential import TangentialSpring
from jdem.pytree import pytree_dataclass, replace, static_field

CoulombReference = Literal["repulsive_part", "absolute_normal"]
COULOMB_REFERENCES: tuple[str, ...] = ("repulsive_part", "absolute_normal")


@pytree_dataclass
class ContactForces:
    """Result of a contact law for a batch of contacts.

    Attributes:
        normal_force_N: f_n (N), repulsive positive, shape (...,); 0 where not in contact.
        tangential_force_N: f_t (N), shape (..., 3), acting on particle i.
        history: updated `ContactHistory` (zeros where not in contact).
        branch: `NormalBranch` code of the normal force, int8, shape (...,).
        sliding: whether the tangential force is at the Coulomb limit, bool, shape (...,).
    """

    normal_force_N: Array
    tangential_force_N: Array
    history: ContactHistory
    branch: Array
    sliding: Array

    def force_on_i_N(self, normal: Array) -> Array:
        """Total force F = f_n n + f_t on particle i (N), shape (..., 3)."""
        return self.normal_force_N[..., None] * normal + self.tangential_force_N


@pytree_dataclass
class ContactLaw:
    """A contact law built from separate parts (MercuryDPM style).

    Attributes:
        spring: the normal spring (`HystereticSpring` for Luding's model, `LinearSpring`).
        adhesion: the adhesive floor (`LinearAdhesion`; kc = 0 for none).
        dashpot: the normal viscosity.
        tangential: the tangential spring with Coulomb limit.
        coulomb_reference: static, ``"repulsive_part"`` (default) or ``"absolute_normal"``.
    """

    spring: HystereticSpring | LinearSpring
    adhesion: LinearAdhesion
    dashpot: NormalDashpot
    tangential: TangentialSpring
    coulomb_reference: str = static_field(default="repulsive_part")

    def __post_init__(self) -> None:
        if self.coulomb_reference not in COULOMB_REFERENCES:
            raise ValueError(
                f"coulomb_reference = {self.coulomb_reference!r} is not allowed; "
                f"allowed values: {', '.join(COULOMB_REFERENCES)}"
            )

    def with_adhesion_and_friction(
        self, adhesive_stiffness_N_per_m: Array | float, friction_coefficient: Array | float
    ) -> "ContactLaw":
        """This law with kc (N/m) and the contact friction μ replaced, e.g. by traced values (gradients, sweeps)."""
        return replace(
            self,
            adhesion=replace(self.adhesion, adhesive_stiffness_N_per_m=adhesive_stiffness_N_per_m),
            tangential=replace(self.tangential, friction_coefficient=friction_coefficient),
        )

    def evaluate(
        self, kinematics: ContactKinematics, history: ContactHistory, time_step_s: Array | float
    ) -> ContactForces:
        """Forces and updated history after one time step of length `time_step_s` (s)."""
        overlap = kinematics.overlap_m
        in_contact = overlap > 0.0
        response = self.spring.respond(overlap, kinematics.effective_diameter_m, history.max_overlap_m)
        response = self.adhesion.clamp(response, overlap)
        normal_force = response.force_N + self.dashpot.force_N(kinematics.normal_velocity_m_per_s)
        if self.coulomb_reference == "repulsive_part":
            friction_normal_force = jnp.maximum(normal_force - self.adhesion.adhesive_force_N(overlap), 0.0)
        else:
            friction_normal_force = jnp.abs(normal_force)
        tangential_force, spring, sliding = self.tangential.respond(
            history.tangential_spring_m,
            kinematics.normal,
            kinematics.tangential_velocity_m_per_s,
            friction_normal_force,
            time_step_s,
        )
        contact_vector = in_contact[..., None]
        return ContactForces(
            normal_force_N=jnp.where(in_contact, normal_force, 0.0),
            tangential_force_N=jnp.where(contact_vector, tangential_force, 0.0),
            history=ContactHistory(
                max_overlap_m=jnp.where(in_contact, response.max_overlap_m, 0.0),
                tangential_spring_m=jnp.where(contact_vector, spring, 0.0),
            ),
            branch=jnp.where(in_contact, response.branch, jnp.int8(NormalBranch.NO_CONTACT)),
            sliding=in_contact & sliding,
        )


def luding_law(
    elastic_stiffness_N_per_m: float = 500.0,
    plastic_over_elastic: float = 1.0 / 5.0,
    adhesive_over_elastic: float = 1.0 / 5.0,
    tangential_over_elastic: float = 1.0 / 25.0,
    friction_coefficient: float = 0.01,
    normal_viscosity_kg_per_s: float = 0.002,
    tangential_over_normal_viscosity: float = 1.0 / 4.0,
    plastic_depth_ratio: float = 0.05,
    coulomb_reference: CoulombReference = "repulsive_part",
) -> ContactLaw:
    """A `ContactLaw` from the paper's ratios (defaults: paper Sect. 2.2, kc/k2 = 1/5).

    Values are not validated here; configs are validated once at the boundary
    (`jdem.config`).
    """
    k2 = elastic_stiffness_N_per_m
    return ContactLaw(
        spring=HystereticSpring(
            plastic_stiffness_N_per_m=plastic_over_elastic * k2,
            elastic_stiffness_N_per_m=k2,
            plastic_depth_ratio=plastic_depth_ratio,
        ),
        adhesion=LinearAdhesion(adhesive_stiffness_N_per_m=adhesive_over_elastic * k2),
        dashpot=NormalDashpot(viscosity_kg_per_s=normal_viscosity_kg_per_s),
        tangential=TangentialSpring(
            stiffness_N_per_m=tangential_over_elastic * k2,
            viscosity_kg_per_s=tangential_over_normal_viscosity * normal_viscosity_kg_per_s,
            friction_coefficient=friction_coefficient,
        ),
        coulomb_reference=coulomb_reference,
    )


def linear_law(
    normal_stiffness_N_per_m: float,
    tangential_stiffness_N_per_m: float,
    normal_viscosity_kg_per_s: float,
    tangential_viscosity_kg_per_s: float,
    friction_coefficient: float,
) -> ContactLaw:
    """A linear spring-dashpot with tangential history and no adhesion (LIGGGHTS' hooke/stiffness)."""
    return ContactLaw(
        spring=LinearSpring(stiffness_N_per_m=normal_stiffness_N_per_m),
        adhesion=LinearAdhesion(adhesive_stiffness_N_per_m=0.0),
        dashpot=NormalDashpot(viscosity_kg_per_s=normal_viscosity_kg_per_s),
        tangential=TangentialSpring(
            stiffness_N_per_m=tangential_stiffness_N_per_m,
            viscosity_kg_per_s=tangential_viscosity_kg_per_s,
            friction_coefficient=friction_coefficient,
        ),
        coulomb_reference="absolute_normal",
    )
