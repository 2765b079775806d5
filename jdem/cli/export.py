"""`jdem export RUN.h5 [--xdmf PATH]`: (re)write the XDMF sidecar of a run file.

`jdem run` writes `run.xdmf` beside `run.h5` with every checkpoint; this
command rewrites it (holding the run's writer lock, so not while `jdem run` writes it), e.g. for a run file copied without it or after a killed
run (the sidecar then lists all snapshots in the file). Open the .xdmf in
ParaView with the "Xdmf3 Reader".
"""

from __future__ import annotations

import argparse
from pathlib import Path

from jdem.errors import ConfigError
from jdem.runs.file_safety import writer_lock
from jdem.runs.run_file import write_xdmf, xdmf_path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("export", help="write the XDMF sidecar of a run file (for ParaView)")
    parser.add_argument("run", type=Path, help="the run file (HDF5)")
    parser.add_argument("--xdmf", type=Path, default=None, help="where to write it (default: RUN with suffix .xdmf)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing sidecar")
    parser.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> int:
    target = xdmf_path(args.run) if args.xdmf is None else args.xdmf
    if target.suffix.lower() != ".xdmf":
        raise ConfigError("--xdmf", str(target), "a file name ending in .xdmf")
    if not target.parent.is_dir():
        raise ConfigError("--xdmf", str(target), "a file in an existing directory")
    if target.exists() and args.run.exists() and target.samefile(args.run):
        raise ConfigError("--xdmf", str(target), "a file other than the run file")
    if target.exists() and not args.force:
        raise ConfigError("--xdmf", str(target), "a new file", f"{target} exists (use --force to overwrite)")
    # the default sidecar is the run's own (a running `jdem run` rewrites it): its writer holds the run's lock
    locked = args.run if target == xdmf_path(args.run) else target
    with writer_lock(locked, "--xdmf"):
        if target.exists() and not args.force:  # again, now that no other writer can create it
            raise ConfigError("--xdmf", str(target), "a new file", f"{target} exists (use --force to overwrite)")
        print(f"wrote {write_xdmf(args.run, target)}")
    return 0
