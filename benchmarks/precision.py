"""float32 against float64 on the settled bed (issue 6): rate ratio and drift.

For each model (``linear``, ``luding``; `benchmarks.settled_bed`) the same
settled bed (`benchmarks.prepared.settled`, float64 positions) is started
three times with `initialize` (velocities zero, histories empty):

- ``f64``: float64, the reference;
- ``f32``: float32 (positions, velocities, particles and contact history;
  time stays float64);
- ``f64q``: float64 from the positions rounded to float32, a chaos baseline:
  how far two float64 runs drift whose start differs only by the float32
  rounding of the positions. Where f32's drift is of the size of f64q's, it is
  the bed's sensitivity to a tiny perturbation, not an accumulating error of
  float32 arithmetic.

They run `--steps` steps in chunks of `--chunk` steps (`jdem.simulate.engine.run_chunk`,
compiled ahead of time), the chunks of the three alternating, and after every
chunk the runs are compared with f64:

- positions: max and rms over particles of |x − x_f64| (minimum image in x, y)
  over the mean radius;
- kinetic energy at the chunk's end, |E − E_f64| / E_f64;
- the bottom wall's force on the bed, z component, mean over the chunk
  (`ChunkDiagnostics.wall_force_N`), relative difference (and its value over
  the bed's weight);
- the mean coordination number 2 C / N (C: touching pairs at the chunk's end).

Rate ratio: particle-steps/s of f32 over f64, the median of the per-pair
ratios of back-to-back chunks (the drift chunks, then `--rate-repetitions`
more pairs from the final states), and the median rates.

    python -m benchmarks.precision --count 2000 --steps 4000 --chunk 1000
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time

import numpy as np

import jdem  # noqa: F401  (enables float64)
import jax
import jax.numpy as jnp

from jdem.simulate.engine import compiled_chunk, run_chunk

from benchmarks.prepared import load_average, settled
from benchmarks.settled_bed import DENSITY_KG_PER_M3, contact_law

GRAVITY_M_PER_S2 = 9.81
RUNS = ("f64", "f32", "f64q")


def position_difference(a: np.ndarray, b: np.ndarray, side_m: float) -> np.ndarray:
    """|a − b| per particle (m), minimum image in x and y."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    d[:, :2] -= side_m * np.round(d[:, :2] / side_m)
    return np.linalg.norm(d, axis=1)


def relative(value: float, reference: float) -> float:
    return abs(value - reference) / abs(reference) if reference != 0.0 else (0.0 if value == 0.0 else math.inf)


def compare_model(model: str, count: int, steps: int, chunk: int, rate_repetitions: int) -> dict:
    bed = settled(model, count)
    law = contact_law(model)
    weight_N = DENSITY_KG_PER_M3 * 4.0 / 3.0 * math.pi * float(np.sum(bed.radius_m**3)) * GRAVITY_M_PER_S2
    dtypes = {"f64": jnp.float64, "f32": jnp.float32, "f64q": jnp.float64}
    starts = {"f64": bed.position_m, "f32": bed.position_m, "f64q": bed.position_m.astype(np.float32).astype(np.float64)}
    particles = {name: bed.particles(dtypes[name]) for name in RUNS}
    states = {name: bed.state(law, dtypes[name], starts[name]) for name in RUNS}
    systems = {name: bed.system for name in RUNS}
    compile_s = {}
    for name in ("f64", "f32"):
        start = time.perf_counter()
        compiled_chunk(bed.system, chunk).lower(states[name], law, particles[name]).compile()
        compile_s[name] = time.perf_counter() - start
    for name in ("f64", "f32"):  # the jit's own first call (it compiles again), outside the timing
        jax.block_until_ready(compiled_chunk(bed.system, chunk)(states[name], law, particles[name]))
    seconds = {name: [] for name in RUNS}
    rows = []
    for index in range(steps // chunk):
        diagnostics = {}
        for name in RUNS:
            start = time.perf_counter()
            systems[name], states[name], _, diagnostics[name] = run_chunk(systems[name], states[name], law, particles[name], chunk)
            jax.block_until_ready(states[name])
            seconds[name].append(time.perf_counter() - start)
        reference = diagnostics["f64"]
        row = {"steps": (index + 1) * chunk, "load_average": load_average(), "f32_over_f64_rate": seconds["f64"][-1] / seconds["f32"][-1]}
        for name in RUNS:
            d = diagnostics[name]
            entry = {
                "kinetic_energy_J": float(d.kinetic_energy_J),
                "bottom_force_N": float(d.wall_force_N[0, 2]),
                "bottom_force_over_weight": float(d.wall_force_N[0, 2]) / weight_N,
                "coordination": 2.0 * int(d.contact_count) / count,
                "rebuilds": int(d.rebuilds),
            }
            if name != "f64":
                distance = position_difference(states[name].motion.position_m, states["f64"].motion.position_m, bed.side_m)
                entry.update(
                    position_max_over_radius=float(distance.max()) / bed.mean_radius_m,
                    position_rms_over_radius=float(np.sqrt(np.mean(distance**2))) / bed.mean_radius_m,
                    kinetic_energy_relative=relative(float(d.kinetic_energy_J), float(reference.kinetic_energy_J)),
                    bottom_force_relative=relative(float(d.wall_force_N[0, 2]), float(reference.wall_force_N[0, 2])),
                )
            row[name] = entry
        rows.append(row)
    ratios = [row["f32_over_f64_rate"] for row in rows]
    for _ in range(rate_repetitions):  # more back-to-back pairs from the final states (no state is advanced)
        pair = {}
        for name in ("f64", "f32"):
            function = compiled_chunk(systems[name], chunk)
            start = time.perf_counter()
            jax.block_until_ready(function(states[name], law, particles[name]))
            pair[name] = time.perf_counter() - start
            seconds[name].append(pair[name])
        ratios.append(pair["f64"] / pair["f32"])
    rate = {name: count * chunk / statistics.median(seconds[name]) for name in RUNS}
    return {
        "model": model,
        "count": count,
        "chunk": chunk,
        "compile_s": compile_s,
        "particle_steps_per_s": rate,
        "f32_over_f64_rate": statistics.median(ratios),
        "f32_over_f64_rate_per_pair": ratios,
        "load_average_end": load_average(),
        "seconds": seconds,
        "weight_N": weight_N,
        "mean_radius_m": bed.mean_radius_m,
        "rows": rows,
    }


def format_table(results: list[dict]) -> str:
    lines = []
    for result in results:
        lines.append(
            f"{result['model']}, N = {result['count']}: f32/f64 rate {result['f32_over_f64_rate']:.3f} (median of "
            f"{len(result['f32_over_f64_rate_per_pair'])} back-to-back pairs: "
            f"{', '.join(f'{r:.2f}' for r in result['f32_over_f64_rate_per_pair'])}; load at end {result['load_average_end']}) "
            f"(median rates f64 {result['particle_steps_per_s']['f64']:.3g}, f32 {result['particle_steps_per_s']['f32']:.3g} "
            f"p-steps/s; compile f64 {result['compile_s']['f64']:.1f} s, f32 {result['compile_s']['f32']:.1f} s)"
        )
        header = (
            f"{'steps':>6}{'run':>6}{'max|dx|/a':>11}{'rms|dx|/a':>11}{'dE/E':>9}{'dFz/Fz':>9}"
            f"{'Fz/W':>8}{'Z':>7}{'E (J)':>10}{'f32/f64':>9}  load"
        )
        lines += [header, "-" * len(header)]
        for row in result["rows"]:
            for name in RUNS:
                e = row[name]
                lines.append(
                    f"{row['steps']:>6}{name:>6}"
                    + (
                        f"{e['position_max_over_radius']:>11.2e}{e['position_rms_over_radius']:>11.2e}"
                        f"{e['kinetic_energy_relative']:>9.2e}{e['bottom_force_relative']:>9.2e}"
                        if name != "f64" else f"{'':>11}{'':>11}{'':>9}{'':>9}"
                    )
                    + f"{e['bottom_force_over_weight']:>8.4f}{e['coordination']:>7.3f}{e['kinetic_energy_J']:>10.2e}"
                    + (f"{row['f32_over_f64_rate']:>9.3f}  {row['load_average']}" if name == "f32" else "")
                )
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", choices=("linear", "luding"), default=["linear", "luding"])
    parser.add_argument("--count", type=int, default=2000)
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--chunk", type=int, default=1000)
    parser.add_argument("--rate-repetitions", type=int, default=4, help="extra f64/f32 chunk pairs timed for the rate ratio")
    args = parser.parse_args(argv)
    results = [compare_model(model, args.count, args.steps, args.chunk, args.rate_repetitions) for model in args.models]
    print(format_table(results))
    print(json.dumps({"backend": jax.default_backend(), "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
