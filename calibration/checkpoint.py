"""The calibration's checkpoint: everything needed to continue a calibration bit for bit, written atomically.

`calib/calibration.checkpoint.h5` (HDF5), rewritten after every iteration:

- `/state/...`: every leaf of the simulation state to continue from (as a run's checkpoint,
  `jdem.runs.checkpoint`), `/optimizer/...`: the optax state's leaves, `/z`: the parameters (2,)
  in (log kc/k2, logit μ), `/last_locus/pressure_Pa`, `/last_locus/shear_stress_Pa`: the
  locus bins of the average of the last iteration's windows (for the plot), `/responses/...`: every
  iteration's z, group residuals and counts, for the regressed Jacobian (after the first iteration),
  `/selection/...`: the running sums that select the locus (a `BinSums`, after the first iteration);
- attributes: `format` = "jdem-calibration-checkpoint", `schema_version`, `identity` (the JSON
  of what the calibration is: target, settings, start, cell; a resume must match it),
  `history` (the JSON list of the iterations' `IterationRecord`s), the contact-list sizes,
  `compile_s`, and `sha256` over all of it (`jdem.runs.checkpoint.digest`), verified on load.

Written like a run's checkpoint: built in memory, written to a temporary, fsynced and renamed
(`jdem.runs.run_file.write_hdf5_atomically`), so the file on disk is always a whole iteration's.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import h5py
import jax.numpy as jnp
import numpy as np
import optax

from jdem.analysis.coarse_graining import BinSums
from jdem.errors import ConfigError
from jdem.runs.checkpoint import digest, leaves_by_name, tree_from_leaves
from jdem.runs.run_file import CorruptFileError, check_schema, open_h5, read_all, write_hdf5_atomically
from jdem.simulate.contact_list import ContactListSpec
from jdem.simulate.engine import SimulationState, System

from calibration.optimizer import IterationRecord, Progress, ResponseHistory

FORMAT = "jdem-calibration-checkpoint"
SCHEMA_VERSION = 2  # 2 (2026-12-20): residuals of the iteration's average, its selection's sums, the responses


@dataclasses.dataclass(frozen=True)
class SavedCalibration:
    """A calibration checkpoint as read: its progress and the compile time so far (s)."""

    progress: Progress
    compile_s: float


def _contact_list(spec: ContactListSpec) -> dict[str, Any]:
    return {field.name: getattr(spec, field.name) for field in dataclasses.fields(spec)}


def save_calibration(
    path: Path, identity: dict[str, Any], progress: Progress, compile_s: float
) -> None:
    """Write the checkpoint atomically (`FileWriteError` on a failed write; the previous one is then kept)."""
    arrays = {f"state/{name}": value for name, value in leaves_by_name(progress.state).items()}
    arrays |= {f"optimizer/{name}": value for name, value in leaves_by_name(progress.optimizer_state).items()}
    arrays["z"] = np.asarray(progress.z, dtype=np.float64)
    arrays["last_locus/pressure_Pa"] = np.asarray(progress.last_locus[0], dtype=np.float64)
    arrays["last_locus/shear_stress_Pa"] = np.asarray(progress.last_locus[1], dtype=np.float64)
    if progress.selection_sums is not None:
        arrays |= {f"selection/{name}": value for name, value in leaves_by_name(progress.selection_sums).items()}
    if progress.responses is not None:
        arrays |= {f"responses/{name}": np.asarray(getattr(progress.responses, name), dtype=np.float64) for name in ("count", "residual", "z_free")}
    metadata = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "identity": json.dumps(identity, sort_keys=True),
        "history": json.dumps([dataclasses.asdict(record) for record in progress.history]),
        "contact_list": json.dumps(_contact_list(progress.system.contact_list)),
        "compile_s": float(compile_s),
    }

    def fill(handle: h5py.File) -> None:
        for name, value in arrays.items():
            handle.create_dataset(name, data=value)
        handle.attrs.update(metadata)
        handle.attrs["sha256"] = digest(arrays, metadata)

    write_hdf5_atomically(path, "the calibration checkpoint", fill)


def _record(row: dict[str, Any]) -> IterationRecord:
    tuples = {"step_z", "standard_error_z", "curvature_z"}
    return IterationRecord(**{key: tuple(value) if key in tuples else value for key, value in row.items()})


def load_calibration(
    path: Path,
    identity: dict[str, Any],
    system: System,
    state_template: SimulationState,
    optimizer_template: optax.OptState,
) -> SavedCalibration:
    """Read and verify the checkpoint; `ConfigError` if it is of another calibration (listing what differs)."""
    handle, _ = open_h5(path)
    with handle:
        check_schema(path, handle.attrs, FORMAT, SCHEMA_VERSION)
        if int(handle.attrs["schema_version"]) < SCHEMA_VERSION:
            message = (
                f"{path} was written by an older jdem whose objective was the measured windows' own loci; "
                "its iterations cannot be continued with the average's: use --force to start again"
            )
            raise ConfigError("--resume", str(path), f"a calibration checkpoint of schema version {SCHEMA_VERSION}", message)
        metadata = {key: (value.item() if isinstance(value, np.generic) else value) for key, value in handle.attrs.items()}
        arrays = read_all(handle)
    stored = metadata.pop("sha256", None)
    if stored != digest(arrays, metadata):
        raise CorruptFileError(path, "checksum mismatch: the calibration checkpoint is corrupt")
    saved_identity = json.loads(metadata["identity"])
    expected = json.loads(json.dumps(identity, sort_keys=True))
    if saved_identity != expected:
        keys = sorted(key for key in set(saved_identity) | set(expected) if saved_identity.get(key) != expected.get(key))
        differences = "; ".join(f"{key}: {saved_identity.get(key)!r} in the checkpoint, {expected.get(key)!r} now" for key in keys)
        message = f"{path} is the checkpoint of another calibration ({differences}); use the same options, or --force to start again"
        raise ConfigError("--resume", str(path), "the same target, config and options as the checkpoint's", message)

    def group(prefix: str) -> dict[str, np.ndarray]:
        return {name[len(prefix) + 1:]: value for name, value in arrays.items() if name.startswith(prefix + "/")}

    state = tree_from_leaves(state_template, group("state"), f"{path} /state")
    optimizer_state = tree_from_leaves(optimizer_template, group("optimizer"), f"{path} /optimizer")
    system = dataclasses.replace(system, contact_list=ContactListSpec(**json.loads(metadata["contact_list"])))
    history = tuple(_record(row) for row in json.loads(metadata["history"]))
    locus = (arrays["last_locus/pressure_Pa"], arrays["last_locus/shear_stress_Pa"])
    stored = group("responses")
    responses = ResponseHistory(stored["z_free"], stored["residual"], stored["count"]) if stored else None
    selection = group("selection")
    selection_sums = BinSums(**{name: jnp.asarray(value) for name, value in selection.items()}) if selection else None
    progress = Progress(
        np.asarray(arrays["z"], dtype=np.float64), system, state, optimizer_state, history, locus, responses, selection_sums,
    )
    return SavedCalibration(progress, float(metadata["compile_s"]))


def check_resumable(path: Path) -> None:
    """Raise `ConfigError` if there is no checkpoint to resume from."""
    if not path.is_file():
        raise ConfigError("--resume", str(path), "an existing calibration checkpoint (run without --resume first)")
