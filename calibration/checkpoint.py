"""The calibration's checkpoint: everything needed to continue a calibration bit for bit, written atomically.

`calib/calibration.checkpoint.h5` (HDF5), rewritten after every iteration:

- `/optimizer/...`: the optax state's leaves, `/z`: the parameters (2,) in (log kc/k2, logit μ);
- with a termination-locus target, the locus cell: `/state/...`: every leaf of its simulation state (as a
  run's checkpoint, `jdem.runs.checkpoint`), `/last_locus/pressure_Pa`, `/last_locus/shear_stress_Pa`: the
  locus bins of the average of the last iteration's windows (for the plot), `/responses/...`: every
  iteration's z, group residuals and counts, for the regressed Jacobian (after the first iteration),
  `/selection/...`: the running sums that select the locus (a `BinSums`, after the first iteration);
- with tester targets, the tester: `/tester/cell_K/state/...` the state of pre-shear cell K,
  `/tester/model_values` the last iteration's responses, `/tester/responses/...` as `/responses/...`;
- attributes: `format` = "jdem-calibration-checkpoint", `schema_version`, `identity` (the JSON
  of what the calibration is: targets, settings, start, cells; a resume must match it, a setting added
  to jdem since the checkpoint was written counting as its default, `identity_differences`),
  `history` (the JSON list of the iterations' `IterationRecord`s), the contact-list sizes of the locus
  cell (`contact_list`) and of the tester's cells (`tester_contact_lists`), `tester_start_particle_steps`,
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

from calibration.loop import IterationRecord, LocusProgress, Progress
from calibration.regression import ResponseHistory
from calibration.settings import CalibrationSettings
from calibration.tester_block import TesterCell, TesterProgress

FORMAT = "jdem-calibration-checkpoint"
SCHEMA_VERSION = 3  # 2 (2026-12-20): residuals of the iteration's average, its selection's sums, the responses; 3: the tester


@dataclasses.dataclass(frozen=True)
class SavedCalibration:
    """A calibration checkpoint as read: its progress, the particle-steps of each tester cell's start and the compile
    time so far (s)."""

    progress: Progress
    tester_start_particle_steps: tuple[int, ...]
    compile_s: float


@dataclasses.dataclass(frozen=True)
class Templates:
    """The structures a checkpoint's leaves are read into (their values are not used): the locus cell's system and
    state (None without a locus target), the tester's system and a cell's state (None without tester targets), and
    the optax state."""

    locus_system: System | None
    locus_state: SimulationState | None
    tester_system: System | None
    tester_state: SimulationState | None
    optimizer_state: optax.OptState


def _contact_list(spec: ContactListSpec) -> dict[str, Any]:
    return {field.name: getattr(spec, field.name) for field in dataclasses.fields(spec)}


def _responses(prefix: str, responses: ResponseHistory | None) -> dict[str, np.ndarray]:
    if responses is None:
        return {}
    return {f"{prefix}/{name}": np.asarray(getattr(responses, name), dtype=np.float64) for name in ("count", "residual", "z_free")}


def save_calibration(
    path: Path, identity: dict[str, Any], progress: Progress, tester_start_particle_steps: tuple[int, ...], compile_s: float
) -> None:
    """Write the checkpoint atomically (`FileWriteError` on a failed write; the previous one is then kept)."""
    arrays = {f"optimizer/{name}": value for name, value in leaves_by_name(progress.optimizer_state).items()}
    arrays["z"] = np.asarray(progress.z, dtype=np.float64)
    metadata: dict[str, Any] = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "identity": json.dumps(identity, sort_keys=True),
        "history": json.dumps([dataclasses.asdict(record) for record in progress.history]),
        "tester_start_particle_steps": json.dumps([int(steps) for steps in tester_start_particle_steps]),
        "compile_s": float(compile_s),
    }
    locus = progress.locus
    if locus is not None:
        arrays |= {f"state/{name}": value for name, value in leaves_by_name(locus.state).items()}
        arrays["last_locus/pressure_Pa"] = np.asarray(locus.last_locus[0], dtype=np.float64)
        arrays["last_locus/shear_stress_Pa"] = np.asarray(locus.last_locus[1], dtype=np.float64)
        if locus.selection_sums is not None:
            arrays |= {f"selection/{name}": value for name, value in leaves_by_name(locus.selection_sums).items()}
        arrays |= _responses("responses", locus.responses)
        metadata["contact_list"] = json.dumps(_contact_list(locus.system.contact_list))
    tester = progress.tester
    if tester is not None:
        for index, cell in enumerate(tester.cells):
            arrays |= {f"tester/cell_{index}/state/{name}": value for name, value in leaves_by_name(cell.state).items()}
        arrays["tester/model_values"] = np.asarray(tester.model_values, dtype=np.float64)
        arrays |= _responses("tester/responses", progress.tester_responses)
        metadata["tester_contact_lists"] = json.dumps([_contact_list(cell.system.contact_list) for cell in tester.cells])

    def fill(handle: h5py.File) -> None:
        for name, value in arrays.items():
            handle.create_dataset(name, data=value)
        handle.attrs.update(metadata)
        handle.attrs["sha256"] = digest(arrays, metadata)

    write_hdf5_atomically(path, "the calibration checkpoint", fill)


def _record(row: dict[str, Any]) -> IterationRecord:
    tuples = {name for name, value in row.items() if isinstance(value, list)}
    return IterationRecord(**{key: tuple(value) if key in tuples else value for key, value in row.items()})


def identity_differences(saved: dict[str, Any], identity: dict[str, Any]) -> str:
    """What differs between a checkpoint's identity `saved` and the calibration's `identity`, for people ("" where
    they are the same). A setting that `saved` does not record was added to jdem after the checkpoint was written,
    and the older jdem ran as its default does: it is compared as that default."""
    saved, expected = (json.loads(json.dumps(mapping, sort_keys=True)) for mapping in (saved, identity))
    if "settings" in saved and "settings" in expected:
        defaults = json.loads(json.dumps(dataclasses.asdict(CalibrationSettings())))
        later = {key: defaults[key] for key in expected["settings"] if key not in saved["settings"] and key in defaults}
        saved = {**saved, "settings": {**later, **saved["settings"]}}
    keys = sorted(key for key in set(saved) | set(expected) if saved.get(key) != expected.get(key))
    return "; ".join(f"{key}: {saved.get(key)!r} in the checkpoint, {expected.get(key)!r} now" for key in keys)


def load_calibration(path: Path, identity: dict[str, Any], templates: Templates) -> SavedCalibration:
    """Read and verify the checkpoint; `ConfigError` if it is of another calibration (listing what differs)."""
    handle, _ = open_h5(path)
    with handle:
        check_schema(path, handle.attrs, FORMAT, SCHEMA_VERSION)
        if int(handle.attrs["schema_version"]) < SCHEMA_VERSION:
            message = (
                f"{path} was written by an older jdem (before the tester's targets and the joint objective); "
                "its iterations cannot be continued: use --force to start again"
            )
            raise ConfigError("--resume", str(path), f"a calibration checkpoint of schema version {SCHEMA_VERSION}", message)
        metadata = {key: (value.item() if isinstance(value, np.generic) else value) for key, value in handle.attrs.items()}
        arrays = read_all(handle)
    stored = metadata.pop("sha256", None)
    if stored != digest(arrays, metadata):
        raise CorruptFileError(path, "checksum mismatch: the calibration checkpoint is corrupt")
    differences = identity_differences(json.loads(metadata["identity"]), identity)
    if differences:
        message = f"{path} is the checkpoint of another calibration ({differences}); use the same options, or --force to start again"
        raise ConfigError("--resume", str(path), "the same targets, configs and options as the checkpoint's", message)

    def group(prefix: str) -> dict[str, np.ndarray]:
        return {name[len(prefix) + 1:]: value for name, value in arrays.items() if name.startswith(prefix + "/")}

    def responses(prefix: str) -> ResponseHistory | None:
        stored = group(prefix)
        return ResponseHistory(stored["z_free"], stored["residual"], stored["count"]) if stored else None

    optimizer_state = tree_from_leaves(templates.optimizer_state, group("optimizer"), f"{path} /optimizer")
    history = tuple(_record(row) for row in json.loads(metadata["history"]))
    locus = None
    if templates.locus_system is not None:
        assert templates.locus_state is not None
        state = tree_from_leaves(templates.locus_state, group("state"), f"{path} /state")
        system = dataclasses.replace(templates.locus_system, contact_list=ContactListSpec(**json.loads(metadata["contact_list"])))
        selection = group("selection")
        selection_sums = BinSums(**{name: jnp.asarray(value) for name, value in selection.items()}) if selection else None
        last_locus = (arrays["last_locus/pressure_Pa"], arrays["last_locus/shear_stress_Pa"])
        locus = LocusProgress(system, state, last_locus, responses("responses"), selection_sums)
    tester = None
    if templates.tester_system is not None:
        assert templates.tester_state is not None
        cells = []
        for index, sizes in enumerate(json.loads(metadata["tester_contact_lists"])):
            state = tree_from_leaves(templates.tester_state, group(f"tester/cell_{index}/state"), f"{path} /tester/cell_{index}/state")
            cells.append(TesterCell(dataclasses.replace(templates.tester_system, contact_list=ContactListSpec(**sizes)), state))
        tester = TesterProgress(tuple(cells), np.asarray(arrays["tester/model_values"], dtype=np.float64))
    progress = Progress(np.asarray(arrays["z"], dtype=np.float64), optimizer_state, history, locus, tester, responses("tester/responses"))
    return SavedCalibration(progress, tuple(json.loads(metadata["tester_start_particle_steps"])), float(metadata["compile_s"]))


def check_resumable(path: Path) -> None:
    """Raise `ConfigError` if there is no checkpoint to resume from."""
    if not path.is_file():
        raise ConfigError("--resume", str(path), "an existing calibration checkpoint (run without --resume first)")
