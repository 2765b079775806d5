"""The native contact kernels' shared library: built on first use, cached, loaded and registered with XLA.

`jdem/simulate/native/*.cc` (`pair_pass.cc`: the fused pair pass and the walls pass of
`jdem.simulate.pair_pass`, and their tangent passes; `contact_search.cc`: the candidate search of
`jdem.simulate.contact_list`; `common.h`: what they share; `dual.h`: the tangent passes' dual numbers) are compiled with the system's C++ compiler (`$CXX`, default `c++`) against the XLA FFI headers that jaxlib ships
(`jax.ffi.include_dir()`) into one library, `$XDG_CACHE_HOME/jdem/native/<key>/libjdem_native.so`
(default `~/.cache/jdem/native`). The key hashes the sources, the compiler's version, the flags and the CPU's
feature flags (the build uses `-march=native`), so a changed kernel, compiler or machine builds
anew; a file lock lets parallel processes (pytest workers, a sweep beside a run) build it once.
The first build takes about 30 s on the 2-core development machine.

`kernel_targets()` returns the names of the registered XLA custom-call targets, or None where
the kernels cannot be had (no compiler, a failed build: the reason is logged once as a warning, and
the engine then evaluates contacts with the JAX reference, which gives the same physics more slowly).
`JDEM_NATIVE_KERNEL=0` turns the kernel off on purpose (a JAX-only comparison).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import math
import os
import shlex
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
from filelock import FileLock

from jdem.atomic_files import replace_atomically
from jdem.simulate.space import FreeSpace, PeriodicBox, PeriodicSector, Space
from jdem.simulate.walls import CylinderWall, PlaneWall, Wall

SOURCE_DIRECTORY = Path(__file__).with_name("native")
SOURCES = ("pair_pass.cc", "contact_search.cc")
HEADERS = ("common.h", "dual.h")
HANDLER_SYMBOLS = {
    "pair": "JdemPairPass",
    "walls": "JdemWallsPass",
    "pair_tangents": "JdemPairPassTangents",
    "walls_tangents": "JdemWallsPassTangents",
    "search": "JdemContactSearch",
}
LIBRARY_NAME = "libjdem_native.so"
COMPILER_FLAGS = ("-O3", "-march=native", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math", "-std=c++17", "-fPIC", "-shared")
DISABLE_VARIABLE = "JDEM_NATIVE_KERNEL"

_log = logging.getLogger(__name__)


class NativeBuildError(RuntimeError):
    """The native kernel could not be compiled or loaded (the message says why)."""


def cache_directory() -> Path:
    """Where built libraries live: `$XDG_CACHE_HOME/jdem/native` (default `~/.cache/jdem/native`)."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    return Path(root) / "jdem" / "native"


def _compiler() -> list[str]:
    return shlex.split(os.environ.get("CXX", "c++"))


def _cpu_features() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return os.uname().machine
    return next((line for line in lines if line.startswith(("flags", "Features"))), os.uname().machine)


def build_key() -> str:
    """Hash of everything the library's bytes depend on."""
    compiler = _compiler()
    try:
        version = subprocess.run([*compiler, "--version"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        raise NativeBuildError(f"no C++ compiler ({' '.join(compiler)}, set $CXX): {error}") from error
    digest = hashlib.sha256()
    sources = [(SOURCE_DIRECTORY / name).read_bytes() for name in (*SOURCES, *HEADERS)]
    for part in (*sources, version.encode(), " ".join(COMPILER_FLAGS).encode(), _cpu_features().encode(),
                 jax.ffi.include_dir().encode()):
        digest.update(part)
        digest.update(b"\0")
    return digest.hexdigest()[:16]


def build_library(key: str) -> Path:
    """The library for `key`, compiled now unless cached. Raises `NativeBuildError`."""
    directory = cache_directory() / key
    library = directory / LIBRARY_NAME
    if library.exists():
        return library
    directory.mkdir(parents=True, exist_ok=True)
    with FileLock(str(directory / "build.lock")):
        if library.exists():
            return library
        with tempfile.TemporaryDirectory(dir=directory) as scratch:
            partial = Path(scratch) / LIBRARY_NAME
            sources = [str(SOURCE_DIRECTORY / name) for name in SOURCES]
            command = [*_compiler(), *COMPILER_FLAGS, f"-I{jax.ffi.include_dir()}", *sources, "-o", str(partial)]
            result = subprocess.run(command, capture_output=True, text=True)
            if result.returncode != 0:
                raise NativeBuildError(f"{' '.join(command)} failed:\n{result.stderr[-4000:]}")
            replace_atomically(partial, library)  # a power cut leaves no truncated library
    return library


@dataclass(frozen=True)
class KernelTargets:
    """Names of the registered custom-call targets (CPU): the pair pass, the walls pass, their tangent passes
    (forward-mode derivatives on dual numbers) and the candidate search."""

    pair: str
    walls: str
    pair_tangents: str
    walls_tangents: str
    search: str


@functools.lru_cache(maxsize=1)
def kernel_targets() -> KernelTargets | None:
    """The registered custom-call targets of the contact kernels (CPU), or None if they are off or unavailable."""
    if os.environ.get(DISABLE_VARIABLE, "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    try:
        key = build_key()
        library = ctypes.CDLL(str(build_library(key)))
        handlers = {name: getattr(library, symbol) for name, symbol in HANDLER_SYMBOLS.items()}
    except (NativeBuildError, OSError, AttributeError) as error:
        _log.warning("jdem: the native contact kernels are not available, contacts use the JAX law (slower): %s", error)
        return None
    targets = KernelTargets(**{name: f"jdem_{name}_{key}" for name in HANDLER_SYMBOLS})
    for name, handler in handlers.items():
        jax.ffi.register_ffi_target(getattr(targets, name), jax.ffi.pycapsule(handler), platform="cpu")
    return targets


ContactImplementation = Literal["native", "jax"]
CONTACT_IMPLEMENTATIONS: tuple[str, ...] = ("native", "jax")


def check_implementation(implementation: str) -> None:
    """Raise ValueError naming the allowed values unless `implementation` is one of CONTACT_IMPLEMENTATIONS."""
    if implementation not in CONTACT_IMPLEMENTATIONS:
        raise ValueError(
            f"implementation = {implementation!r} is not allowed; allowed values: {', '.join(CONTACT_IMPLEMENTATIONS)}"
        )


SPACE_KINDS = {FreeSpace: 0, PeriodicBox: 1, PeriodicSector: 2}
"""The kernels' `space_kind` attribute for each space they implement."""


def space_operand(space: Space, dtype: jnp.dtype) -> jax.Array:
    """The kernels' space operand (8,): box size (3), periodic flags (3), cos and sin of the sector angle."""
    if isinstance(space, PeriodicBox):
        size, periodic = [u - l for u, l in zip(space.upper, space.lower)], [float(p) for p in space.periodic]
    else:
        size, periodic = [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]
    angle = space.angle_rad if isinstance(space, PeriodicSector) else 0.0
    return jnp.asarray([*size, *periodic, math.cos(angle), math.sin(angle)], dtype)


WALL_KINDS = {"plane": 0, "cylinder, particles inside": 1, "cylinder, particles outside": 2}
"""The walls kernel's code for each kind of wall (`WallKind` in pair_pass.cc)."""


def walls_operand(walls: tuple[Wall, ...], dtype: jnp.dtype) -> jax.Array:
    """The walls kernel's walls operand (W, 10), a row per wall: its kind (`WALL_KINDS`), a plane's point (3)
    and normal (3), a cylinder's radius, the rotation rate about z, the radius from which a plane's surface
    rotates (unused entries 0)."""
    rows = []
    for wall in walls:
        if isinstance(wall, PlaneWall):
            rows.append([WALL_KINDS["plane"], *wall.point_m, *wall.normal, 0.0, wall.rotation_rad_per_s,
                         wall.rotating_beyond_radius_m])
        elif isinstance(wall, CylinderWall):
            kind = WALL_KINDS["cylinder, particles inside" if wall.particles_inside else "cylinder, particles outside"]
            rows.append([kind, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, wall.radius_m, wall.rotation_rad_per_s, 0.0])
        else:
            raise TypeError(f"walls: {type(wall).__name__} is not a wall the native kernel knows (PlaneWall, CylinderWall)")
    return jnp.asarray(rows, dtype).reshape(len(walls), 10)
