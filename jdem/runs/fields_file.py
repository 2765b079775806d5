"""fields.h5: the coarse-grained toroidal fields that `jdem fields` writes, and an h5py-only reader.

Schema (version 1; the table with units and meanings is in docs/averaging.md,
"fields.h5"). Nr, Nz = radial and height bins, T = snapshots averaged.

    /                     attrs: format = "jdem-fields", schema_version = 1, jdem_version,
                          run_file, run_id, scenario, config_toml (the run's config),
                          window_from_s, window_to_s (the requested window; +inf: to the end),
                          sector_angle_rad, kernel ("bin" | "gaussian"),
                          kernel_radial_width_m, kernel_height_width_m (0 for "bin"),
                          wall_inner_radius_m, wall_outer_radius_m, wall_bottom_m (the wall correction),
                          include_tangential, occupied_volume_fraction,
                          run_particle_count, run_last_step (the run's particles and its time
                          steps at the last snapshot averaged: what making the fields took;
                          absent in files written before 2026-12-20)
    /window/time_s        (T,)           s    the snapshots averaged
    /grid/radial_edges_m  (Nr + 1,)      m
    /grid/height_edges_m  (Nz + 1,)      m
    /grid/volume_m3       (Nr, Nz)       m³   bin volumes Φ r_b Δr Δz
    /fields/<name>        every field of `jdem.analysis.coarse_graining.ToroidalFields`, under its own
                          name, shapes (Nr,), (Nz,), (), (Nr, Nz), (Nr, Nz, 3) or (Nr, Nz, 3, 3)
                          in (r, φ, z), with its `units` attribute (`FIELD_UNITS`)
    /blocks/              only with `jdem fields --blocks B` (B >= 2; files without it have none):
                          the window's snapshots in B consecutive blocks (`BlockStresses`)
    /blocks/snapshot_count   (B,)           1    snapshots in each block
    /blocks/pressure_Pa      (B, Nr, Nz)    Pa   p of each block's fields
    /blocks/shear_stress_Pa  (B, Nr, Nz)    Pa   |τ| of each block's fields

Every dataset has the Fletcher-32 checksum filter. The file is written under a
temporary name and renamed into place. This module imports h5py and numpy
only (not JAX), so reading is fast and works where JAX is not installed:

    from jdem.runs.fields_file import read_fields
    stored = read_fields("fields.h5")
    pressure = stored.arrays["pressure_Pa"]          # (Nr, Nz), Pa
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

from jdem import __version__
from jdem.runs.run_file import CorruptFileError, check_schema, open_h5, write_hdf5_atomically

if TYPE_CHECKING:
    from jdem.analysis.coarse_graining import ToroidalFields

FORMAT = "jdem-fields"
SCHEMA_VERSION = 1

# units of every field of `ToroidalFields`, in its order ("1": dimensionless, a count or a mask)
FIELD_UNITS: dict[str, str] = {
    "radius_m": "m",
    "height_m": "m",
    "snapshot_count": "1",
    "inside_fraction": "1",
    "occupied": "1",
    "volume_fraction": "1",
    "bulk_density_kg_per_m3": "kg/m^3",
    "coordination_number": "1",
    "mean_overlap_m": "m",
    "mean_normal_force_N": "N",
    "velocity_m_per_s": "m/s",
    "angular_velocity_rad_per_s": "rad/s",
    "strain_rate_per_s": "1/s",
    "shear_plane_angle_rad": "rad",
    "strain_rate_valid": "1",
    "stress_contact_normal_Pa": "Pa",
    "stress_contact_tangential_Pa": "Pa",
    "stress_kinetic_Pa": "Pa",
    "stress_Pa": "Pa",
    "pressure_Pa": "Pa",
    "shear_stress_Pa": "Pa",
    "deviatoric_stress_Pa": "Pa",
    "deviatoric_invariant_Pa": "Pa",
}


@dataclasses.dataclass(frozen=True)
class AveragingSetup:
    """Everything fields.h5 records besides the fields: where they come from and how they were averaged.

    Attributes:
        run_file: the run file averaged (as given on the command line).
        run_id: its run id.
        scenario: its scenario ("ring_cell").
        config_toml: its full config (TOML), e.g. for the contact parameters.
        window_from_s, window_to_s: the requested window (s); `window_to_s` is +inf for "to the end".
        snapshot_times_s: (T,) times of the snapshots averaged (s).
        sector_angle_rad: Φ.
        radial_edges_m: (Nr + 1,) bin edges in r (m).
        height_edges_m: (Nz + 1,) bin edges in z (m).
        kernel: "bin" or "gaussian".
        kernel_radial_width_m, kernel_height_width_m: the Gaussian's standard deviations (m); 0 for "bin".
        wall_inner_radius_m, wall_outer_radius_m, wall_bottom_m: the walls of the wall correction (m).
        include_tangential: whether `stress_Pa` (and p, |τ|, q, σ_D) include the tangential contact forces.
        occupied_volume_fraction: bins with ν at or below this count as empty.
        run_particle_count: N, the run's particles (walls' grains included); None where the file
            does not record it (written before 2026-12-20).
        run_last_step: the run's time steps at the last snapshot averaged; None as above.
    """

    run_file: str
    run_id: str
    scenario: str
    config_toml: str
    window_from_s: float
    window_to_s: float
    snapshot_times_s: np.ndarray
    sector_angle_rad: float
    radial_edges_m: np.ndarray
    height_edges_m: np.ndarray
    kernel: str
    kernel_radial_width_m: float
    kernel_height_width_m: float
    wall_inner_radius_m: float
    wall_outer_radius_m: float
    wall_bottom_m: float
    include_tangential: bool
    occupied_volume_fraction: float
    run_particle_count: int | None = None
    run_last_step: int | None = None

    @property
    def run_particle_steps(self) -> int | None:
        """N × the run's steps up to the last snapshot averaged (the cost of the run the fields come from); None if unrecorded."""
        if self.run_particle_count is None or self.run_last_step is None:
            return None
        return self.run_particle_count * self.run_last_step

    @property
    def averaging_time_s(self) -> float:
        """t_av: the time between the first and the last snapshot averaged (s); 0 for one snapshot."""
        return float(self.snapshot_times_s[-1] - self.snapshot_times_s[0])

    @property
    def kernel_height_scale_m(self) -> float:
        """The kernel's extent in z (m): w_z for the Gaussian, the mean bin height for the bin kernel."""
        return self.kernel_height_width_m if self.kernel == "gaussian" else float(np.diff(self.height_edges_m).mean())

    @property
    def volume_m3(self) -> np.ndarray:
        """(Nr, Nz) bin volumes Φ r_b Δr Δz (m³)."""
        radial, height = self.radial_edges_m, self.height_edges_m
        ring = 0.5 * self.sector_angle_rad * np.diff(radial**2)
        return ring[:, None] * np.diff(height)[None, :]


# root attributes: the scalar fields of `AveragingSetup` (its arrays are datasets); the optional ones
# are absent from older files (and from a file whose setup leaves them None)
_OPTIONAL_ATTRIBUTES = ("run_particle_count", "run_last_step")
_SCALAR_ATTRIBUTES = tuple(
    field.name
    for field in dataclasses.fields(AveragingSetup)
    if field.name not in ("snapshot_times_s", "radial_edges_m", "height_edges_m", *_OPTIONAL_ATTRIBUTES)
)
_SETUP_DATASETS = (
    ("window/time_s", "snapshot_times_s", "s"),
    ("grid/radial_edges_m", "radial_edges_m", "m"),
    ("grid/height_edges_m", "height_edges_m", "m"),
)


@dataclasses.dataclass(frozen=True)
class BlockStresses:
    """p and |τ| of the fields of B consecutive blocks of a window's snapshots (batch means).

    Their scatter gives the standard error of the window's p and |τ| in each bin
    (`jdem.analysis.locus.block_standard_error`), valid where a block is longer than the
    fluctuations' correlation time.

    Attributes:
        snapshot_count: (B,) snapshots in each block (consecutive, sizes differing by at most one).
        pressure_Pa: (B, Nr, Nz) p of each block (Pa).
        shear_stress_Pa: (B, Nr, Nz) |τ| of each block (Pa).
    """

    snapshot_count: np.ndarray
    pressure_Pa: np.ndarray
    shear_stress_Pa: np.ndarray

    def __post_init__(self) -> None:
        blocks = self.snapshot_count.shape[0]
        if blocks < 2 or self.pressure_Pa.shape != self.shear_stress_Pa.shape or self.pressure_Pa.shape[0] != blocks:
            raise ValueError(
                f"blocks: need B >= 2 blocks of equal shapes, got counts {self.snapshot_count.shape}, "
                f"p {self.pressure_Pa.shape}, |tau| {self.shear_stress_Pa.shape}"
            )

    @property
    def count(self) -> int:
        """B."""
        return int(self.snapshot_count.shape[0])


_BLOCK_DATASETS = (("snapshot_count", "1"), ("pressure_Pa", "Pa"), ("shear_stress_Pa", "Pa"))


@dataclasses.dataclass(frozen=True)
class StoredFields:
    """A fields file read back: its setup, every field as a numpy array by `ToroidalFields` name, and the
    block stresses where the file has them (else None)."""

    path: Path
    jdem_version: str
    setup: AveragingSetup
    arrays: dict[str, np.ndarray]
    blocks: BlockStresses | None = None

    @property
    def bin_count(self) -> int:
        """Nr · Nz."""
        return int(self.arrays["pressure_Pa"].size)


def _create(handle: h5py.File, name: str, values: np.ndarray, units: str) -> None:
    handle.create_dataset(name, data=values, fletcher32=values.ndim > 0).attrs["units"] = units


def write_fields(path: str | Path, setup: AveragingSetup, fields: ToroidalFields, blocks: BlockStresses | None = None) -> Path:
    """Write `fields`, `setup` and the `blocks` (if any) to the HDF5 file `path` (atomically: a temporary file
    renamed into place)."""
    path = Path(path)
    names = [field.name for field in dataclasses.fields(fields)]
    missing_units = sorted(set(names) - set(FIELD_UNITS))
    if missing_units:
        raise ValueError(f"fields without units in FIELD_UNITS: {missing_units}")

    def fill(handle: h5py.File) -> None:
        handle.attrs.update({"format": FORMAT, "schema_version": SCHEMA_VERSION, "jdem_version": __version__})
        handle.attrs.update({name: getattr(setup, name) for name in _SCALAR_ATTRIBUTES})
        handle.attrs.update({name: getattr(setup, name) for name in _OPTIONAL_ATTRIBUTES if getattr(setup, name) is not None})
        for name, attribute, units in _SETUP_DATASETS:
            _create(handle, name, np.asarray(getattr(setup, attribute), np.float64), units)
        _create(handle, "grid/volume_m3", setup.volume_m3, "m^3")
        for name in names:
            _create(handle, f"fields/{name}", np.asarray(getattr(fields, name)), FIELD_UNITS[name])
        if blocks is not None:
            for name, units in _BLOCK_DATASETS:
                _create(handle, f"blocks/{name}", np.asarray(getattr(blocks, name)), units)

    write_hdf5_atomically(path, "the fields file", fill)
    return path


def _attribute(value: object) -> object:
    """An HDF5 attribute as a plain Python value (numpy scalars and bytes converted)."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_fields(path: str | Path) -> StoredFields:
    """Read a fields file; raises `jdem.runs.run_file.CorruptFileError` (a `ConfigError`) if it is missing, corrupt or not one."""
    path = Path(path)
    handle, _ = open_h5(path)
    with handle:
        check_schema(path, handle.attrs, FORMAT, SCHEMA_VERSION)
        try:
            scalars = {name: _attribute(handle.attrs[name]) for name in _SCALAR_ATTRIBUTES}
            scalars |= {name: int(handle.attrs[name]) for name in _OPTIONAL_ATTRIBUTES if name in handle.attrs}
            arrays = {attribute: handle[name][()] for name, attribute, _ in _SETUP_DATASETS}
            fields = {name: handle[f"fields/{name}"][()] for name in FIELD_UNITS}
            blocks = BlockStresses(**{name: handle[f"blocks/{name}"][()] for name, _ in _BLOCK_DATASETS}) if "blocks" in handle else None
            version = str(_attribute(handle.attrs["jdem_version"]))
        except KeyError as error:
            raise CorruptFileError(path, f"lacks what its schema requires ({error})") from None
        except OSError as error:
            raise CorruptFileError(path, f"unreadable data ({error})") from None
        except ValueError as error:
            raise CorruptFileError(path, f"inconsistent blocks ({error})") from None
    if blocks is not None and blocks.pressure_Pa.shape[1:] != fields["pressure_Pa"].shape:
        raise CorruptFileError(path, f"blocks of shape {blocks.pressure_Pa.shape[1:]} for fields of {fields['pressure_Pa'].shape}")
    return StoredFields(path=path, jdem_version=version, setup=AveragingSetup(**scalars, **arrays), arrays=fields, blocks=blocks)
