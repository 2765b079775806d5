"""How many kernels a step runs: the operations in XLA's optimised program (issue 13, the small-cell floor).

XLA:CPU runs each top-level operation of a compiled program (mostly loop fusions) as one kernel
call, each a pass over its arrays, so their number sets a step's fixed cost on a small cell and
the memory traffic on a large one. For the pair forces of the settled Luding bed
(`benchmarks.prepared`, N = `--count`) and for one step of that bed and of the demo's ring cell
(`jdem/presets/demo.toml`, after its cached filling), this compiles the function (nothing is timed)
and counts the operations of its entry computation, and those of the computations its loops and
conditionals call (the step's contact-list rebuild is such a branch, taken only when due), by
opcode, leaving out fusions' insides and the one-operation reducers of scatters and
reductions; and the shapes the pair forces' fusions write.

    python -m benchmarks.hlo_ops --count 8000
"""

from __future__ import annotations

import argparse
import collections
import re
import tomllib

import jdem  # noqa: F401  (enables float64)
import jax

from jdem.scenarios import build_scenario, parse_config
from jdem.simulate.engine import initialize, make_step, pair_forces

from benchmarks.prepared import settled
from benchmarks.settled_bed import contact_law
from benchmarks.small_cell import DEMO_CONFIG

BOOKKEEPING = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast"}
REDUCERS = {"add", "maximum", "minimum", "and", "or", "multiply"}
# "%name = shape opcode(": the shape is one token or a tuple "(f64[...], s8[...])" (multi-output fusions, custom calls)
OPERATION = re.compile(r"=\s*(\([^()]*\)|\S+)\s+([a-z][\w-]*)\(")


def operation_counts(compiled_text: str) -> tuple[collections.Counter, collections.Counter, list[str]]:
    """Opcode counts of the entry and of the called computations, and the result shapes of the entry's fusions."""
    entry: collections.Counter = collections.Counter()
    called: collections.Counter = collections.Counter()
    fusion_shapes: list[str] = []
    for computation in re.split(r"\n(?=\S)", compiled_text):
        name = computation.split(" ", 1)[0]
        if "fused" in name or name.startswith("HloModule"):
            continue
        operations = [(shape, opcode) for shape, opcode in OPERATION.findall(computation) if opcode not in BOOKKEEPING]
        if len(operations) == 1 and operations[0][1] in REDUCERS:
            continue
        counts = entry if computation.startswith("ENTRY") else called
        counts.update(opcode for _, opcode in operations)
        if computation.startswith("ENTRY"):
            fusion_shapes += [shape for shape, opcode in operations if opcode == "fusion"]
    return entry, called, fusion_shapes


def report(label: str, compiled_text: str, shapes: bool = False) -> None:
    entry, called, fusion_shapes = operation_counts(compiled_text)
    for part, counts in (("entry", entry), ("loops and branches", called)):
        if counts:
            print(f"{label}, {part}: {sum(counts.values())} operations: "
                  + ", ".join(f"{opcode} {n}" for opcode, n in counts.most_common()))
    if shapes:
        for shape, n in collections.Counter(fusion_shapes).most_common():
            print(f"    {n:3d} fusions write {shape}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=8000, help="particles of the settled Luding bed")
    args = parser.parse_args(argv)
    bed = settled("luding", args.count)
    law = contact_law("luding")
    particles, system = bed.particles(), bed.system
    state = bed.state(law)
    pairs = jax.jit(pair_forces, static_argnums=(0, 5)).lower(
        system.space, law, particles, state.motion, state.contacts, system.time_step_s).compile()
    print(f"Luding bed, N = {bed.count}, {state.contacts.pairs.shape[0]} pair slots")
    report("  pair forces", pairs.as_text(), shapes=True)
    report("  step", jax.jit(make_step(system)).lower(state, law, particles).compile().as_text())
    demo = build_scenario(parse_config(tomllib.loads(DEMO_CONFIG.read_text())))
    demo_state = initialize(demo.system, demo.law, demo.particles, demo.initial_position_m, dtype=demo.dtype)
    print(f"demo ring cell, N = {demo.particles.count}, {demo_state.contacts.pairs.shape[0]} pair slots")
    report("  step", jax.jit(make_step(demo.system)).lower(demo_state, demo.law, demo.particles).compile().as_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
