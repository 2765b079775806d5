"""Wall time of a six-member `jdem sweep` against the same six `jdem run`s, one after another and two at a time.

The work: the paper's six adhesion strengths kc/k2 = 0, 0.1, 0.2, 0.4, 0.6, 1
on one config (default `experiments/box_settle.toml`, 500 particles settling,
shortened to `--duration` s), each case a fresh command, as a user runs it:

- ``sweep``: `jdem sweep CONFIG --values contact.adhesive_over_elastic=... --out DIR`
  (one vmapped program of six members on one device);
- ``sweep_2_devices``: the same with `--devices 2` (the members split over two
  CPU devices, `jax.sharding`);
- ``runs_sequential``: six `jdem run CONFIG --set contact.adhesive_over_elastic=...`
  one after another;
- ``runs_two_at_a_time``: the same six runs, two processes side by side (a new
  one starts when one ends).

Each wall time includes the commands' start-up, compilation and output. The
1-minute load average (`os.getloadavg()`) before the first case and after each
is printed with it: these are wall-clock timings on a shared machine.

    python -m benchmarks.sweep --duration 0.05 --json sweep.json
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

ADHESION = (0.0, 0.1, 0.2, 0.4, 0.6, 1.0)  # the paper's kc/k2
KEY = "contact.adhesive_over_elastic"


def _jdem(*arguments: str) -> None:
    """Run `jdem ARGUMENTS` in a fresh process; raises `RuntimeError` with its stderr if it fails."""
    result = subprocess.run([sys.executable, "-m", "jdem", *arguments, "--no-progress"], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"jdem {' '.join(arguments)} failed ({result.returncode}): {result.stderr}")


def _timed(work: Callable[[], object]) -> dict[str, float]:
    """Wall time of `work()` (s) and the 1-minute load average after it."""
    started = time.monotonic()
    work()
    return {"wall_s": time.monotonic() - started, "load_average_1min": os.getloadavg()[0]}


def cases(config: Path, duration_s: float, folder: Path) -> dict[str, Callable[[], object]]:
    """The four cases on `config` shortened to `duration_s` (s), writing under `folder`."""
    common = ("--set", f"run.duration_s={duration_s}")
    values = f"{KEY}=" + ",".join(f"{value:g}" for value in ADHESION)

    def sweep(devices: int) -> Callable[[], object]:
        out = folder / f"sweep_{devices}"
        return lambda: _jdem("sweep", str(config), "--values", values, "--out", str(out), "--devices", str(devices), *common)

    def run(value: float) -> None:
        _jdem("run", str(config), "--out", str(folder / f"run_{value:g}.h5"), "--force", "--set", f"{KEY}={value}", *common)

    def side_by_side() -> None:
        with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
            list(pool.map(run, ADHESION))

    return {
        "sweep": sweep(1),
        "sweep_2_devices": sweep(2),
        "runs_sequential": lambda: [run(value) for value in ADHESION],
        "runs_two_at_a_time": side_by_side,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("experiments/box_settle.toml"), help="the config (TOML)")
    parser.add_argument("--duration", type=float, default=0.05, help="simulated time of each member (s), default 0.05")
    parser.add_argument("--json", type=Path, help="also write the results here (JSON)")
    args = parser.parse_args(argv)
    result: dict[str, object] = {
        "config": str(args.config),
        "duration_s": args.duration,
        "adhesive_over_elastic": list(ADHESION),
        "cpu_count": os.cpu_count(),
        "load_average_1min_before": os.getloadavg()[0],
    }
    with tempfile.TemporaryDirectory(prefix="jdem-sweep-benchmark-") as folder:
        for name, work in cases(args.config, args.duration, Path(folder)).items():
            result[name] = _timed(work)
            print(f"{name:>20}: {result[name]['wall_s']:7.1f} s  (load average {result[name]['load_average_1min']:.2f})", flush=True)
    print(json.dumps(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
