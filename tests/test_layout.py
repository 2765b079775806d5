"""The package layout: imports follow the data flow, never against it (docs/architecture.md).

Every .py file under jdem/ (and calibration/, once it exists) is parsed with
`ast`; its imports are every `import` and `from ... import` anywhere in it
(also inside functions and `if TYPE_CHECKING:` blocks; relative imports are
resolved against the module's package; `from P import name` counts as an import
of the module P.name where that is a module of the tree). Dynamic imports
(`importlib.import_module`, `__import__`) are not seen.

Rules:

(a) No module in jdem imports jdem.cli or benchmarks, except jdem/__main__.py
    (the `python -m jdem` entry point) and jdem/cli/* itself. Outside jdem/cli,
    no module in jdem imports calibration (calibration sits above jdem; a
    future `jdem calibrate` command may use it).
(b) Layers. Each jdem module has the rank of its layer, `RANKS`:
        loose modules atomic_files, errors, pytree, safe_math and the package jdem itself = 0,
        contact = 1, config = 1.5, simulate = 2, scenarios = 3, analysis = 4,
        forward = 5, runs = 6, plots = 7, cli = 8 (and __main__, its entry point, = 8).
    A module may import only jdem modules of rank <= its own (its own layer
    included). jdem/config.py is 1.5: it holds the typed TOML sections, and
    `ContactConfig` builds a `ContactLaw` (`jdem.contact.law`) and checks the
    time step against the collision time (`jdem.contact.timestep`), so it sits
    just above contact; contact does not import it (a law is built from
    numbers, not from a config), while simulate and everything above may. A
    module in a layer that is not in `RANKS` (a new subpackage or loose
    module) fails the test until it is given a rank here and in
    docs/architecture.md.
(b') Within jdem/cli, a subcommand module imports no other subcommand module:
    only the package jdem.cli (exit codes, `main`) and jdem.cli.options (shared
    argparse helpers). Library code shared by commands belongs in jdem.runs.
(c) jdem/analysis/* imports neither h5py nor argparse nor tqdm (it works on
    arrays in memory; files are jdem.runs); jdem/simulate/* and jdem/contact/*
    import neither h5py nor argparse.
(d) calibration/* does not import jdem.cli (it may import the rest of jdem).
(e) Every module under jdem (and calibration) has a module docstring.
(f) jdem/runs/__init__.py is a docstring only, and the h5py-only readers and
    writers of jdem.runs import no JAX.

`test_the_checker_flags_bad_imports` feeds synthetic sources with bad imports to
the checker, so that a checker that sees nothing cannot pass.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jdem", "calibration")

LOOSE = frozenset({"atomic_files", "errors", "pytree", "safe_math"})  # rank 0, as is the package jdem itself (jdem/__init__.py)
RANKS: dict[str, float] = {
    "contact": 1,
    "config": 1.5,
    "simulate": 2,
    "scenarios": 3,
    "analysis": 4,
    "forward": 5,
    "runs": 6,
    "plots": 7,
    "cli": 8,
    "__main__": 8,  # `python -m jdem`: the command line's entry point
}
CLI_SHARED = frozenset({"jdem.cli", "jdem.cli.options"})  # what a subcommand module may import from jdem.cli
FORBIDDEN_THIRD_PARTY = {
    "jdem.analysis": frozenset({"h5py", "argparse", "tqdm"}),
    "jdem.simulate": frozenset({"h5py", "argparse"}),
    "jdem.contact": frozenset({"h5py", "argparse"}),
}
JAX_FREE_RUNS_MODULES = ("jdem.runs", "jdem.runs.run_file", "jdem.runs.fields_file", "jdem.runs.paths", "jdem.runs.csv_files")


class Source:
    """A module's name, whether it is a package (`__init__.py`), and its text."""

    def __init__(self, name: str, text: str, is_package: bool = False) -> None:
        self.name, self.text, self.is_package = name, text, is_package


def tree_sources() -> dict[str, Source]:
    """Every module under jdem/ and calibration/ by its dotted name."""
    sources = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            name = ".".join(parts[:-1] if is_package else parts)
            sources[name] = Source(name, path.read_text(encoding="utf-8"), is_package)
    return sources


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def imports_of(source: Source, known: set[str]) -> list[tuple[str, int]]:
    """(imported module, line) of every import in `source`, relative ones resolved; for `from P import n`, P and,
    where P.n is a module or package in `known`, P.n too."""
    found = []
    package = source.name if source.is_package else source.name.rpartition(".")[0]
    for node in ast.walk(ast.parse(source.text)):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base_parts = parts[: len(parts) - (node.level - 1)] if node.level > 1 else parts
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found.append((base, node.lineno))
            for alias in node.names:
                candidate = f"{base}.{alias.name}"
                if any(_within(module, candidate) for module in known):
                    found.append((candidate, node.lineno))
    return found


def rank_of(module: str) -> float | None:
    """The layer rank of a jdem module (None for a layer that `RANKS` does not know)."""
    parts = module.split(".")
    if len(parts) == 1 or parts[1] in LOOSE or parts[1] == "__init__":
        return 0
    return RANKS.get(parts[1])


def violations(sources: dict[str, Source]) -> list[str]:
    """Every breach of rules (a)–(d) and (e) (docstrings) in `sources`, as readable lines."""
    known = set(sources)
    found = []
    for name, source in sorted(sources.items()):
        if not ast.get_docstring(ast.parse(source.text)):
            found.append(f"{name}: no module docstring")
        in_jdem, in_calibration = _within(name, "jdem"), _within(name, "calibration")
        in_cli = _within(name, "jdem.cli")
        rank = rank_of(name) if in_jdem else None
        if in_jdem and rank is None:
            found.append(f"{name}: its layer is not in RANKS (give it a rank in tests/test_layout.py and docs/architecture.md)")
        for imported, line in imports_of(source, known):
            where = f"{name}:{line} imports {imported}"
            top = imported.split(".")[0]
            if in_jdem:
                if _within(imported, "benchmarks"):
                    found.append(f"{where}: nothing in jdem imports benchmarks")
                if _within(imported, "jdem.cli") and not (in_cli or name == "jdem.__main__"):
                    found.append(f"{where}: only jdem.cli and jdem.__main__ import jdem.cli")
                if _within(imported, "calibration") and not in_cli:
                    found.append(f"{where}: only jdem.cli may import calibration")
                if _within(imported, "jdem") and rank is not None:
                    imported_rank = rank_of(imported)
                    if imported_rank is None:
                        found.append(f"{where}: a layer that RANKS does not know")
                    elif imported_rank > rank:
                        found.append(f"{where}: rank {imported_rank:g} above its own rank {rank:g} (against the data flow)")
                if in_cli and name != "jdem.cli" and _within(imported, "jdem.cli") and imported not in CLI_SHARED:
                    if imported != name:
                        found.append(f"{where}: a subcommand imports another; shared code goes in jdem.runs or jdem.cli.options")
                for layer, banned in FORBIDDEN_THIRD_PARTY.items():
                    if _within(name, layer) and top in banned:
                        found.append(f"{where}: {layer} imports none of {', '.join(sorted(banned))}")
            if in_calibration and _within(imported, "jdem.cli"):
                found.append(f"{where}: calibration does not import jdem.cli")
    return found


def test_imports_follow_the_layers_and_every_module_has_a_docstring():
    sources = tree_sources()
    assert "jdem.cli" in sources and "jdem.contact.law" in sources  # the walk found the tree
    problems = violations(sources)
    assert not problems, "\n".join(problems)


def test_the_checker_flags_bad_imports():
    doc = '"""A module."""\n'
    bad = {
        "jdem.contact.spring": "import jdem.simulate.engine\n",  # up two layers
        "jdem.contact.configured": "from jdem.config import ContactConfig\n",  # config is 1.5, above contact
        "jdem.simulate.reader": "from ..runs import run_file\n",  # relative, up
        "jdem.analysis.saver": "def save():\n    import h5py\n",  # banned library, inside a function
        "jdem.analysis.progress": "from tqdm import tqdm\n",
        "jdem.contact.options": "import argparse\n",
        "jdem.runs.printer": "from jdem import cli\n",  # the cli, as a name imported from the package
        "jdem.plots.timing": "from benchmarks.peers import run\n",
        "jdem.scenarios.typed": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from jdem.forward import WindowResult\n",
        "jdem.cli.fields2": "from jdem.cli.locus2 import CSV_COLUMNS\n",  # a subcommand importing another
        "jdem.analysis.tuning": "from calibration.fit import fit\n",
        "calibration.fit": "from jdem.cli.locus2 import handle\n",
        "jdem.sidecar": "import jdem.errors\n",  # a layer without a rank
    }
    sources = {name: Source(name, doc + text) for name, text in bad.items()}
    sources["jdem.cli.locus2"] = Source("jdem.cli.locus2", doc)
    sources["jdem.cli"] = Source("jdem.cli", doc, is_package=True)
    sources["jdem.contact.undocumented"] = Source("jdem.contact.undocumented", "import math\n")
    problems = violations(sources)
    for name in [*bad, "jdem.contact.undocumented"]:
        assert any(problem.startswith(f"{name}:") for problem in problems), (name, problems)

    good = {
        "jdem.config": "from jdem.contact.law import ContactLaw\nfrom jdem.contact.timestep import collision_time_s\n",
        "jdem.scenarios.box": "from jdem.config import from_mapping\nfrom ..simulate import engine\nfrom . import packing\n",
        "jdem.scenarios.packing": "import numpy\n",
        "jdem.runs.ring_run2": "import tomllib\nfrom jdem.scenarios import box\nfrom jdem import __version__\n",
        "jdem.cli.locus2": "import argparse\nfrom jdem.cli import EXIT_CONFIG_ERROR\nfrom jdem.cli.options import parse_floats\n",
        "jdem.cli": "def build():\n    from jdem.cli import locus2\n",
        "jdem.cli.options": "import argparse\n",
        "jdem.__main__": "from jdem.cli import main\n",
        "calibration.fit": "from jdem.forward import make_window_map\nfrom jdem.runs.ring_run2 import tomllib\n",
        "jdem.simulate.engine": "import jax\nfrom jdem.contact import law\n",
        "jdem.contact.law": "from jdem.pytree import pytree_dataclass\n",
    }
    sources = {name: Source(name, doc + text, is_package=name == "jdem.cli") for name, text in good.items()}
    assert violations(sources) == []


def test_the_runs_package_imports_no_jax():
    init = ast.parse((ROOT / "jdem" / "runs" / "__init__.py").read_text(encoding="utf-8"))
    assert len(init.body) == 1 and ast.get_docstring(init), "jdem/runs/__init__.py is its docstring only"
    imports = "; ".join(f"import {module}" for module in JAX_FREE_RUNS_MODULES)
    code = f"import sys; {imports}; print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib')))"
    printed = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert printed.strip() == "[]", printed
