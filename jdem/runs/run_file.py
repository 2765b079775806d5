"""Run files: the HDF5 trajectory of a `jdem run`, its XDMF sidecar, and safe file replacement.

Schema (version 2; the full table with units is in docs/output_schema.md).
T = snapshots, N = particles, K = touching contacts summed over all snapshots,
F = the run's float type (float64 or float32, `[run] precision`).

    /                         attrs: format = "jdem-run", schema_version = 2,
                              config_toml (the full config, every default filled in),
                              run_id, scenario, jdem_version, time_step_s, collision_time_s
    /time                     (T,)       float64  s
    /step                     (T,)       int64
    /diagnostics/kinetic_energy (T,)     float64  J   (free particles, translational + rotational)
    /diagnostics/moving_boundary_torque (T,)  float64  N m  axial torque on the free particles from the
                              moving boundary, mean over the chunk that ends at the snapshot (NaN at t = 0)
    /diagnostics/resting_boundary_torque (T,) float64  N m  the same from the resting boundary
    /particles/position       (T, N, 3)  F        m
    /particles/velocity       (T, N, 3)  F        m/s
    /particles/angular_velocity (T, N, 3) F       rad/s
    /particles/radius         (N,)       F        m
    /particles/mass           (N,)       F        kg
    /particles/fixed          (N,)       bool
    /contacts/offsets         (T+1,)     int64    rows offsets[t]:offsets[t+1] belong to snapshot t
    /contacts/pairs           (K, 2)     int32    particle ids i < j
    /contacts/normal_force    (K,)       F        N   f_n, repulsive positive
    /contacts/tangential_force (K, 3)    F        N   f_t on particle i
    /contacts/overlap         (K,)       F        m   δ > 0
    /contacts/max_overlap     (K,)       F        m   δ_max (history after the step)
    /contacts/branch          (K,)       int8     `jdem.contact.history.NormalBranch`

Only touching particle–particle pairs (δ > 0) are stored; wall contacts are
not. Every dataset has a `units` attribute and the Fletcher-32 checksum filter.

Writing: the file is created complete with snapshot 0 (built in memory,
`write_hdf5_atomically`) under a temporary name and renamed into place. Each further snapshot is appended by opening the file,
resizing the datasets, flushing, then extending `/time` (the commit marker:
`/time` gives T, longer datasets are the remains of an interrupted append) and
flushing again, and closing. Appends run in HDF5's SWMR mode, so a process
killed during an append leaves a consistent file; such a file still carries
the "open for writing" flag, which `open_run` reads through and
`truncate_run` (used by `jdem run --resume`) repairs. Between appends the file
is closed and readable by any HDF5 tool. Appends do not take HDF5's file
lock, so a reader that keeps the file open cannot make the run fail (such a
reader should open it in SWMR mode, as `open_run` does when it must).

Readers check `format` and `schema_version`: a file of a newer schema is
refused with the version it needs. Version 1 files (no boundary torques) are
read with NaN torques, and a resumed version 1 run keeps its version 1 layout. A truncated or corrupt file raises
`CorruptFileError` (a `ConfigError`: `jdem` exits with code 2).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import xml.etree.ElementTree as ElementTree
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

import h5py
import numpy as np

from jdem.errors import ConfigError
from jdem.atomic_files import replace_atomically, temporary_for, write_image
from jdem.runs.file_safety import checked_writes, require_space

if TYPE_CHECKING:  # the reader needs h5py and numpy only, not JAX
    from jdem.simulate.engine import ContactNetwork

FORMAT = "jdem-run"
SCHEMA_VERSION = 2
LIBVER = ("v110", "v110")  # the oldest format with SWMR; readable by HDF5 >= 1.10

# (dataset under /particles, Snapshot attribute, units), each (T, N, 3)
PARTICLE_SERIES = (
    ("position", "position_m", "m"),
    ("velocity", "velocity_m_per_s", "m/s"),
    ("angular_velocity", "angular_velocity_rad_per_s", "rad/s"),
)
# (dataset, Snapshot attribute, units, dtype), each (T,)
SCALAR_SERIES = (
    ("time", "time_s", "s", np.float64),
    ("step", "step", "1", np.int64),
    ("diagnostics/kinetic_energy", "kinetic_energy_J", "J", np.float64),
    ("diagnostics/moving_boundary_torque", "moving_boundary_torque_Nm", "N m", np.float64),
    ("diagnostics/resting_boundary_torque", "resting_boundary_torque_Nm", "N m", np.float64),
)
SINCE_VERSION_2 = frozenset({"diagnostics/moving_boundary_torque", "diagnostics/resting_boundary_torque"})
# (dataset under /contacts, Contacts attribute, units, row shape, dtype or None for the run's float type), each (K, ...)
CONTACT_FIELDS = (
    ("pairs", "pairs", "1", (2,), np.int32),
    ("normal_force", "normal_force_N", "N", (), None),
    ("tangential_force", "tangential_force_N", "N", (3,), None),
    ("overlap", "overlap_m", "m", (), None),
    ("max_overlap", "max_overlap_m", "m", (), None),
    ("branch", "branch", "1", (), np.int8),
)
CONTACT_CHUNK_ROWS = 4096
WRITE_FLAG_MESSAGE = "already open for write"  # HDF5's error for a file whose writer did not close it
COMMIT_MARKER = "time"  # extended last: its length is the number of complete snapshots


class CorruptFileError(ConfigError):
    """A run file or checkpoint that cannot be read, fails its checksum, or lacks what its schema requires."""

    def __init__(self, path: str | Path, problem: str) -> None:
        super().__init__("file", str(path), "a readable, intact jdem file", f"{path}: {problem}")


@dataclasses.dataclass(frozen=True)
class Contacts:
    """Touching particle–particle contacts of one snapshot, K rows (see the schema for units)."""

    pairs: np.ndarray
    normal_force_N: np.ndarray
    tangential_force_N: np.ndarray
    overlap_m: np.ndarray
    max_overlap_m: np.ndarray
    branch: np.ndarray

    @staticmethod
    def touching(network: ContactNetwork) -> "Contacts":
        """The rows of `network` (device arrays over all C slots) with δ > 0, on the host."""
        overlap = np.asarray(network.overlap_m)
        rows = overlap > 0.0
        return Contacts(
            pairs=np.asarray(network.pairs)[rows],
            normal_force_N=np.asarray(network.normal_force_N)[rows],
            tangential_force_N=np.asarray(network.tangential_force_N)[rows],
            overlap_m=overlap[rows],
            max_overlap_m=np.asarray(network.max_overlap_m)[rows],
            branch=np.asarray(network.branch)[rows],
        )

    @property
    def count(self) -> int:
        return self.pairs.shape[0]


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """One snapshot: time (s), step, particle motion (N, 3), the touching contacts, and the
    boundary's axial torques on the free particles (N m, mean over the chunk before; NaN if unknown)."""

    time_s: float
    step: int
    position_m: np.ndarray
    velocity_m_per_s: np.ndarray
    angular_velocity_rad_per_s: np.ndarray
    kinetic_energy_J: float
    contacts: Contacts
    moving_boundary_torque_Nm: float = float("nan")
    resting_boundary_torque_Nm: float = float("nan")


@dataclasses.dataclass(frozen=True)
class RunHeader:
    """What a run file records once: the run's identity and configuration and the particles (N,)."""

    run_id: str
    scenario: str
    config_toml: str
    jdem_version: str
    time_step_s: float
    collision_time_s: float
    radius_m: np.ndarray
    mass_kg: np.ndarray
    fixed: np.ndarray

    @property
    def attributes(self) -> dict[str, object]:
        return {
            "format": FORMAT,
            "schema_version": SCHEMA_VERSION,
            "run_id": self.run_id,
            "scenario": self.scenario,
            "config_toml": self.config_toml,
            "jdem_version": self.jdem_version,
            "time_step_s": self.time_step_s,
            "collision_time_s": self.collision_time_s,
        }


def _create_series(
    group: h5py.Group, name: str, row_shape: tuple[int, ...], dtype: np.dtype, units: str, chunk_rows: int
) -> None:
    dataset = group.create_dataset(
        name,
        shape=(0,) + row_shape,
        maxshape=(None,) + row_shape,
        chunks=(chunk_rows,) + row_shape,
        dtype=dtype,
        fletcher32=True,
    )
    dataset.attrs["units"] = units


def _append_rows(dataset: h5py.Dataset, rows: np.ndarray) -> None:
    start = dataset.shape[0]
    dataset.resize(start + rows.shape[0], axis=0)
    if rows.shape[0]:
        dataset[start:] = rows


def _append(handle: h5py.File, snapshot: Snapshot, flush: Callable[[], bool | None]) -> None:
    """Append one snapshot; `/time` last, after a flush, so that it marks the snapshot as complete
    (not if the flush returns False: a write failed)."""
    for name, attribute, *_ in CONTACT_FIELDS:
        _append_rows(handle[f"contacts/{name}"], getattr(snapshot.contacts, attribute))
    for name, attribute, _ in PARTICLE_SERIES:
        _append_rows(handle[f"particles/{name}"], getattr(snapshot, attribute)[None])
    committed = int(handle[COMMIT_MARKER].shape[0])
    offsets = handle["contacts/offsets"]
    end = int(offsets[committed]) + snapshot.contacts.count
    offsets.resize(committed + 2, axis=0)
    offsets[committed + 1] = end
    for name, attribute, _, dtype in SCALAR_SERIES:
        if name != COMMIT_MARKER and name in handle:  # a version 1 file has no torques
            _append_rows(handle[name], np.asarray([getattr(snapshot, attribute)], dtype))
    if flush() is False:
        return
    _append_rows(handle[COMMIT_MARKER], np.asarray([snapshot.time_s], np.float64))
    flush()


def write_hdf5_atomically(path: Path, what: str, fill: Callable[[h5py.File], None], **options: object) -> None:
    """Write the HDF5 file `path` that `fill(handle)` builds, atomically; raises `FileWriteError` (naming `what`).

    The file is built in memory, then written to `path.tmp` with plain file writes, fsynced and renamed:
    a full disk is then an ordinary `OSError` (HDF5 itself can crash flushing or closing a file after a
    failed write), and the temporary is removed on failure.
    """
    path = Path(path)
    with temporary_for(path) as temporary, checked_writes(path, what):
        write_image(temporary, hdf5_image(fill, **options))
        replace_atomically(temporary, path)


def hdf5_image(fill: Callable[[h5py.File], None], **options: object) -> memoryview:
    """The bytes of the HDF5 file that `fill(handle)` builds, built in memory (`h5py.File` `options`)."""
    image = io.BytesIO()
    with h5py.File(image, "w", **options) as handle:
        fill(handle)
    return image.getbuffer()


def _checked_flush(handle: h5py.File, failures) -> Callable[[], bool]:  # noqa: ANN001
    """A flush for `_append` that says whether every write so far succeeded (`checked_writes`' failures).

    After a failed write it neither flushes nor lets `_append` go on (it returns False): HDF5 can crash
    flushing a file after a failed write, and an exception raised inside an open SWMR file can crash its close.
    """

    def flush() -> bool:
        if failures.errors:
            return False
        handle.flush()
        return not failures.errors

    return flush


def create_run_file(path: Path, header: RunHeader, first: Snapshot) -> None:
    """Create the run file at `path` (atomically) with the header and snapshot 0."""
    count = header.radius_m.shape[0]
    float_type = header.radius_m.dtype

    def fill(handle: h5py.File) -> None:
        handle.attrs.update(header.attributes)
        particles = handle.create_group("particles")
        constants = (("radius", header.radius_m, "m"), ("mass", header.mass_kg, "kg"), ("fixed", header.fixed, "1"))
        for name, values, units in constants:
            particles.create_dataset(name, data=values, fletcher32=True).attrs["units"] = units
        for name, _, units in PARTICLE_SERIES:
            _create_series(particles, name, (count, 3), float_type, units, 1)
        for name, _, units, dtype in SCALAR_SERIES:
            _create_series(handle, name, (), dtype, units, 1024)
        contacts = handle.create_group("contacts")
        offsets = contacts.create_dataset(
            "offsets", data=np.zeros(1, np.int64), maxshape=(None,), chunks=(1024,), fletcher32=True
        )
        offsets.attrs["units"] = "1"
        for name, _, units, row_shape, dtype in CONTACT_FIELDS:
            _create_series(contacts, name, row_shape, float_type if dtype is None else dtype, units, CONTACT_CHUNK_ROWS)
        _append(handle, first, handle.flush)

    write_hdf5_atomically(path, "the run file", fill, libver=LIBVER)


def _snapshot_bytes(snapshot: Snapshot) -> int:
    """Room an append needs on disk (bytes): the snapshot's arrays twice (chunks, checksums, metadata) + 64 KiB."""
    arrays = [snapshot.position_m, snapshot.velocity_m_per_s, snapshot.angular_velocity_rad_per_s]
    arrays += [getattr(snapshot.contacts, attribute) for _, attribute, *_ in CONTACT_FIELDS]
    return 2 * sum(np.asarray(array).nbytes for array in arrays) + 65536


def append_snapshot(path: Path, snapshot: Snapshot) -> None:
    """Append one snapshot to the run file at `path` (opened in SWMR mode for the append, then closed).

    Raises `FileWriteError` at the first failed write; the snapshot's data are then flushed (or failed)
    before the commit marker is extended, so the file keeps its committed snapshots only.
    """
    require_space(path, "a snapshot to the run file", _snapshot_bytes(snapshot))
    with checked_writes(path, "a snapshot to the run file") as failures:
        with _open_for_swmr_append(path) as handle:
            _append(handle, snapshot, _checked_flush(handle, failures))


def _open_for_swmr_append(path: Path) -> h5py.File:
    """`path` opened read-write in SWMR mode in one call (H5F_ACC_SWMR_WRITE), unlocked.

    Not `h5py.File(path, "r+")` and then `swmr_mode = True`: a writer killed between the two leaves the
    file flagged as open for writing without SWMR, which neither a plain nor an SWMR reader opens.
    """
    access = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    access.set_libver_bounds(h5py.h5f.LIBVER_V110, h5py.h5f.LIBVER_V110)  # LIBVER
    access.set_file_locking(False, True)  # locking=False
    return h5py.File(h5py.h5f.open(os.fsencode(path), h5py.h5f.ACC_RDWR | h5py.h5f.ACC_SWMR_WRITE, access))


def require_file(path: Path) -> None:
    """Raise `ConfigError` ("no such file") unless `path` is an existing file."""
    if not path.is_file():
        raise ConfigError("file", str(path), "an existing file", f"{path}: no such file")


def open_h5(path: Path) -> tuple[h5py.File, bool]:
    """Open an HDF5 file read-only; returns (handle, closed_cleanly). Raises `CorruptFileError`."""
    require_file(path)
    try:
        return h5py.File(path, "r"), True
    except OSError as error:
        if WRITE_FLAG_MESSAGE in str(error):
            # a file whose writer was killed during an SWMR append: consistent, but flagged as open
            with contextlib.suppress(OSError):
                return h5py.File(path, "r", libver=LIBVER, swmr=True), False
        raise CorruptFileError(path, f"not a readable HDF5 file (truncated or corrupt?): {error}") from None


def check_schema(path: Path, attributes: h5py.AttributeManager, kind: str, version: int) -> None:
    """Raise unless the file's `format` is `kind` and its `schema_version` is one this code reads (≤ `version`)."""
    found_kind = attributes.get("format")
    if found_kind != kind:
        raise CorruptFileError(path, f"not a {kind} file (format attribute is {found_kind!r})")
    found = int(attributes.get("schema_version", -1))
    if not 1 <= found <= version:
        raise CorruptFileError(
            path,
            f"written with {kind} schema version {found}; this jdem reads versions 1 to {version} "
            "(a newer jdem is needed)",
        )


class RunFile:
    """A run file opened for reading (use `open_run`). Reads only the T committed snapshots."""

    def __init__(self, path: Path, handle: h5py.File, closed_cleanly: bool) -> None:
        self.path = path
        self.closed_cleanly = closed_cleanly
        self._handle = handle
        check_schema(path, handle.attrs, FORMAT, SCHEMA_VERSION)
        missing = [name for name in ("config_toml", "run_id", "time_step_s") if name not in handle.attrs]
        if missing:
            raise CorruptFileError(path, f"lacks the attribute(s) {', '.join(missing)} that every run file records")
        try:
            self.time_s = handle["time"][:]
            self.radius_m = handle["particles/radius"][:]
            self.mass_kg = handle["particles/mass"][:]
            self.fixed = handle["particles/fixed"][:]
            self.offsets = handle["contacts/offsets"][: self.snapshot_count + 1]
        except (KeyError, OSError) as error:
            raise CorruptFileError(path, f"unreadable or missing dataset ({error})") from None
        self._check_lengths()

    @property
    def snapshot_count(self) -> int:
        return int(self._handle[COMMIT_MARKER].shape[0])

    @property
    def particle_count(self) -> int:
        return int(self._handle["particles/radius"].shape[0])

    @property
    def attributes(self) -> dict[str, object]:
        return dict(self._handle.attrs)

    @property
    def config_toml(self) -> str:
        return str(self._handle.attrs["config_toml"])

    @property
    def run_id(self) -> str:
        return str(self._handle.attrs["run_id"])

    def dataset(self, name: str) -> h5py.Dataset:
        return self._handle[name]

    def dataset_names(self) -> list[str]:
        return _datasets(self._handle)

    def _check_lengths(self) -> None:
        count = self.snapshot_count
        for name in series_names():
            if name in SINCE_VERSION_2 and name not in self._handle:
                continue
            rows = self._handle[name].shape[0]
            if rows < count:
                raise CorruptFileError(self.path, f"{name} has {rows} rows, fewer than the {count} snapshots")
        if self.offsets.shape[0] != count + 1 or self._handle["contacts/pairs"].shape[0] < self.offsets[-1]:
            raise CorruptFileError(self.path, "/contacts/offsets does not match the snapshots and contact rows")

    def snapshot(self, index: int) -> Snapshot:
        """Snapshot `index` (0 ≤ index < T). Raises `CorruptFileError` if its data fail their checksum."""
        if not 0 <= index < self.snapshot_count:
            raise IndexError(f"snapshot {index} of {self.snapshot_count}")
        rows = slice(int(self.offsets[index]), int(self.offsets[index + 1]))
        try:
            contacts = Contacts(
                **{attribute: self._handle[f"contacts/{name}"][rows] for name, attribute, *_ in CONTACT_FIELDS}
            )
            motion = {attribute: self._handle[f"particles/{name}"][index] for name, attribute, _ in PARTICLE_SERIES}
            scalars = {
                attribute: self._handle[name][index].item()
                for name, attribute, *_ in SCALAR_SERIES
                if name in self._handle
            }
        except OSError as error:
            raise CorruptFileError(self.path, f"snapshot {index} is unreadable ({error})") from None
        return Snapshot(contacts=contacts, **motion, **scalars)


def series_names() -> tuple[str, ...]:
    """Datasets with one row per snapshot."""
    return tuple(name for name, *_ in SCALAR_SERIES) + tuple(f"particles/{name}" for name, *_ in PARTICLE_SERIES)


@contextlib.contextmanager
def open_run(path: str | Path) -> Iterator[RunFile]:
    """Open a run file for reading (also one whose writer was killed during an append)."""
    path = Path(path)
    handle, closed_cleanly = open_h5(path)
    try:
        yield RunFile(path, handle, closed_cleanly)
    finally:
        handle.close()


def _target_rows(name: str, snapshot_count: int, contact_rows: int) -> int | None:
    """Rows of dataset `name` in a file of `snapshot_count` snapshots and `contact_rows` contacts (None: constant)."""
    if name in series_names():
        return snapshot_count
    if name == "contacts/offsets":
        return snapshot_count + 1
    if name.startswith("contacts/"):
        return contact_rows
    return None


def _datasets(handle: h5py.Group) -> list[str]:
    names: list[str] = []
    handle.visititems(lambda name, item: names.append(name) if isinstance(item, h5py.Dataset) else None)
    return names


def read_all(handle: h5py.Group) -> dict[str, np.ndarray]:
    """Every dataset under `handle`, read whole, by its path."""
    return {name: handle[name][()] for name in _datasets(handle)}


def differing_datasets(first: str | Path, second: str | Path) -> list[str]:
    """The datasets whose dtype, shape or bytes differ between two HDF5 files, or that only one of them has.

    An empty list means the two files hold bitwise the same data (e.g. a resumed and an uninterrupted run).
    """
    with h5py.File(first, "r") as one, h5py.File(second, "r") as other:
        ours, theirs = read_all(one), read_all(other)
    return sorted(
        name
        for name in ours.keys() | theirs.keys()
        if name not in ours
        or name not in theirs
        or (ours[name].dtype, np.shape(ours[name])) != (theirs[name].dtype, np.shape(theirs[name]))
        or np.asarray(ours[name]).tobytes() != np.asarray(theirs[name]).tobytes()
    )


def truncate_run(path: Path, snapshot_count: int, run_id: str) -> None:
    """Cut the run file back to its first `snapshot_count` snapshots (for `--resume`).

    A cleanly closed file that holds exactly those rows is left as it is; any
    other (more snapshots, the remains of an interrupted append, or not closed
    because its writer was killed during an append) is rewritten into a fresh
    file that replaces it atomically. Never resized in place: a process killed
    while it held the file open read-write without SWMR would leave it flagged
    as open for writing, unreadable. Raises `CorruptFileError` if the file
    belongs to another run or holds fewer snapshots than asked.
    """
    with open_run(path) as run:
        if run.run_id != run_id:
            raise CorruptFileError(path, f"belongs to run {run.run_id}, not to the checkpoint's run {run_id}")
        if run.snapshot_count < snapshot_count:
            found = run.snapshot_count
            raise CorruptFileError(path, f"has {found} snapshots, fewer than the checkpoint's {snapshot_count}")
        contact_rows = int(run.offsets[snapshot_count])
        if run.closed_cleanly and _holds_exactly(run, snapshot_count, contact_rows):
            return
        _rewrite(run, snapshot_count, contact_rows)


def _holds_exactly(run: RunFile, snapshot_count: int, contact_rows: int) -> bool:
    """Whether every series of `run` has exactly the rows of its first `snapshot_count` snapshots."""
    for name in run.dataset_names():
        rows = _target_rows(name, snapshot_count, contact_rows)
        if rows is not None and run.dataset(name).shape[0] != rows:
            return False
    return True


def _rewrite(run: RunFile, snapshot_count: int, contact_rows: int) -> None:
    """Copy the first `snapshot_count` snapshots of `run` into a fresh file that replaces it."""
    with temporary_for(run.path) as temporary, checked_writes(run.path, "the run file"):
        _copy_snapshots(run, temporary, snapshot_count, contact_rows)
        replace_atomically(temporary, run.path)


def _copy_snapshots(run: RunFile, temporary: Path, snapshot_count: int, contact_rows: int) -> None:
    with h5py.File(temporary, "w", libver=LIBVER) as handle:
        handle.attrs.update(run.attributes)
        for name in run.dataset_names():
            source = run.dataset(name)
            rows = _target_rows(name, snapshot_count, contact_rows)
            data = source[:] if rows is None else source[:rows]
            maxshape = None if rows is None else (None,) + source.shape[1:]
            target = handle.create_dataset(name, data=data, maxshape=maxshape, chunks=source.chunks, fletcher32=True)
            target.attrs.update(dict(source.attrs))


def xdmf_path(run_path: Path) -> Path:
    return run_path.with_suffix(".xdmf")


def _data_item(
    parent: ElementTree.Element, reference: str, shape: tuple[int, ...], dtype: np.dtype
) -> ElementTree.Element:
    number_type = "Float" if dtype.kind == "f" else "Int"
    item = ElementTree.SubElement(
        parent,
        "DataItem",
        Dimensions=" ".join(map(str, shape)),
        NumberType=number_type,
        Precision=str(dtype.itemsize),
        Format="HDF",
    )
    item.text = reference
    return item


def _snapshot_slab(
    parent: ElementTree.Element, reference: str, index: int, shape: tuple[int, ...], dtype: np.dtype
) -> None:
    """A HyperSlab selecting row `index` (N, 3) of the (T, N, 3) dataset `reference`."""
    _, count, width = shape
    slab = ElementTree.SubElement(
        parent, "DataItem", ItemType="HyperSlab", Dimensions=f"{count} {width}", Type="HyperSlab"
    )
    selection = ElementTree.SubElement(slab, "DataItem", Dimensions="3 3", Format="XML")
    selection.text = f"{index} 0 0 1 1 1 1 {count} {width}"
    _data_item(slab, reference, shape, dtype)


def write_xdmf(run_path: str | Path, path: str | Path | None = None) -> Path:
    """Write the XDMF 3 sidecar of a run file (default: beside it, `.xdmf`), atomically; returns its path.

    A temporal collection of the committed snapshots, each a point cloud of
    N vertices with the attributes radius, velocity and angular_velocity
    (ParaView: open the .xdmf with the "Xdmf3 Reader", then e.g. a Glyph filter
    with sphere glyphs scaled by radius).
    """
    run_path = Path(run_path)
    path = xdmf_path(run_path) if path is None else Path(path)
    relative = os.path.relpath(run_path.resolve(), path.resolve().parent)
    root = ElementTree.Element("Xdmf", Version="3.0")
    domain = ElementTree.SubElement(root, "Domain")
    collection = ElementTree.SubElement(
        domain, "Grid", Name="particles", GridType="Collection", CollectionType="Temporal"
    )
    with open_run(run_path) as run:
        count = run.particle_count
        position = run.dataset("particles/position")
        series_shape = (run.snapshot_count, count, 3)
        radius_dtype = run.radius_m.dtype
        for index, time in enumerate(run.time_s):
            grid = ElementTree.SubElement(collection, "Grid", Name=f"snapshot_{index}", GridType="Uniform")
            ElementTree.SubElement(grid, "Time", Value=repr(float(time)))
            ElementTree.SubElement(
                grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(count), NodesPerElement="1"
            )
            geometry = ElementTree.SubElement(grid, "Geometry", GeometryType="XYZ")
            _snapshot_slab(geometry, f"{relative}:/particles/position", index, series_shape, position.dtype)
            radius = ElementTree.SubElement(grid, "Attribute", Name="radius", AttributeType="Scalar", Center="Node")
            _data_item(radius, f"{relative}:/particles/radius", (count,), radius_dtype)
            for name in ("velocity", "angular_velocity"):
                attribute = ElementTree.SubElement(grid, "Attribute", Name=name, AttributeType="Vector", Center="Node")
                dtype = run.dataset(f"particles/{name}").dtype
                _snapshot_slab(attribute, f"{relative}:/particles/{name}", index, series_shape, dtype)
    ElementTree.indent(root)
    with temporary_for(path) as temporary, checked_writes(path, "the XDMF sidecar"):
        temporary.write_text('<?xml version="1.0" ?>\n' + ElementTree.tostring(root, encoding="unicode") + "\n")
        replace_atomically(temporary, path)
    return path
