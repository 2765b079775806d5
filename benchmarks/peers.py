"""What the peer modules (`benchmarks.liggghts`, `benchmarks.yade`) share.

A peer case runs in its own Python process (``python -m benchmarks.<peer> ...``),
which starts the peer's program, so that the peak resident memory it reports
(the largest of the peer's processes, `resource.RUSAGE_CHILDREN`) is that
case's own. The case prints one JSON line (a `PeerResult`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

WORK = Path(__file__).parent / ".cache" / "peers"


@dataclasses.dataclass
class PeerResult:
    peer: str  # e.g. "liggghts -np 2"
    model: str  # the jdem model it matches
    count: int
    steps: int
    seconds: list[float]  # wall time of each timed repetition (s)
    particle_steps_per_s: float  # count · steps / median(seconds)
    peak_memory_MiB: float  # largest peer process
    coordination: float  # 2 C / N after the run (benchmarks.same_work)
    wall_pressure_Pa: float  # bottom-wall normal force / box area after the run, as the peer reports it
    peer_coordination: float | None  # the same, as the peer counts it (cross-check)
    version: str
    workdir: str


def peak_children_MiB() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


def install_with_apt(package: str) -> bool:
    """`apt-get install -y package` (after `apt-get update`); True if it worked."""
    apt = shutil.which("apt-get")
    if apt is None:
        print(f"cannot install {package}: apt-get is not available", file=sys.stderr)
        return False
    environment = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for command in ([apt, "update"], [apt, "install", "-y", package]):
        completed = subprocess.run(command, env=environment, capture_output=True, text=True, check=False)
        if completed.returncode != 0:
            print(f"{' '.join(command)} failed: {completed.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
            return False
    return True


def line_buffered(command: list[str]) -> list[str]:
    """Prefix `stdbuf -oL` where available (a peer aborting through MPI otherwise loses its buffered error)."""
    stdbuf = shutil.which("stdbuf")
    return [stdbuf, "-oL", "-eL", *command] if stdbuf else command


def run_logged(command: list[str], workdir: Path, log_name: str, environment: dict | None = None) -> str:
    """Run `command` in `workdir`, keep its output in `workdir/log_name`; raise with the tail on failure."""
    completed = subprocess.run(
        line_buffered(command), cwd=workdir, env=environment, capture_output=True, text=True, check=False
    )
    output = completed.stdout + completed.stderr
    (workdir / log_name).write_text(output)
    if completed.returncode != 0:
        tail = "\n".join(line for line in output.splitlines() if line.strip())[-1500:]
        raise RuntimeError(f"{' '.join(command)} exited with {completed.returncode} (log: {workdir / log_name}):\n{tail}")
    return output


def peer_case_main(
    description: str, run_case: Callable[[Path, int, int, int], PeerResult], parallel_flag: str, parallel_help: str,
    argv: list[str] | None = None,
) -> int:
    """The command line of a peer case: run `run_case(bed, steps, repetitions, parallel)`, print its JSON line."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--bed", type=Path, required=True, help="bed .npz exported by benchmarks.settled_bed --export")
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--repetitions", type=int, default=3)
    parser.add_argument(parallel_flag, dest="parallel", type=int, default=1, metavar="N", help=parallel_help)
    args = parser.parse_args(argv)
    result = run_case(args.bed, args.steps, args.repetitions, args.parallel)
    print(json.dumps(dataclasses.asdict(result)))
    return 0
