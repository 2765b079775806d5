"""Bad inputs to every `jdem` command, one table: exit code 2, a message naming what is wrong, nothing written.

Each row of `ROWS` is one bad input: the command line (with placeholders for
the files it reads, see `Files`), an optional config file (a change to a small
box or ring-cell config, or raw text), optional files that exist beforehand,
the expected exit code and regexes that the stderr message must match (the
option or parameter, the offending value and, where the code states one, the
allowed range). For every row the test checks, besides the exit code and the
message:

- the message is one line, "jdem COMMAND: error: ..." (rows marked
  `one_line=False` are the few with a multi-line message: argparse's usage
  errors and the list of config differences of `--resume`);
- nothing was written: every file and folder under the row's own directory
  (outputs, pre-existing files, the filling cache that XDG_CACHE_HOME points
  to) and under the shared input directories is byte-identical afterwards,
  and the row's output path does not exist (or, pre-existing, is unchanged).

Commands run in-process through `jdem.cli.main` (argparse errors end in
`SystemExit(2)`, which counts as the exit code); the rows marked
`executable=True` run the installed `jdem` script in a subprocess, to check
the exit code a shell sees.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import tomli_w
from ring_helpers import BOX_TABLE, RING_TABLE, write_ring_run

from jdem.cli import EXIT_CONFIG_ERROR, main
from jdem.analysis.coarse_graining import ToroidalFields
from jdem.runs.driver import canonical_config_toml
from jdem.runs.fields_file import FIELD_UNITS, AveragingSetup, write_fields
from jdem.scenarios import parse_config

SNAPSHOT_TIMES_S = np.linspace(0.0, 1.0, 11)
# A box run that fails before it starts (or, for the finished run, completes in one chunk of 100 steps).
BOX_CONFIG = {
    "run": {"duration_s": 4e-4, "particle_count": 8, "seed": 3, "time_step_s": 4e-6, "steps_per_chunk": 100},
    "box": {"size_m": [0.012, 0.012, 0.03]},
}
# A ring cell whose filling would be one tiny chunk, should a row's config unexpectedly be valid.
RING_CONFIG = {
    "scenario": "ring_cell",
    "run": {"duration_s": 1e-3, "particle_count": 50},
    "filling": {"max_duration_s": 1e-4, "steps_per_chunk": 10},
}
DELETE = object()  # a config change that removes the key


def changed(base: dict, changes: dict) -> dict:
    """`base` with the nested `changes` applied (a `DELETE` value removes the key)."""
    merged = dict(base)
    for key, value in changes.items():
        if value is DELETE:
            merged.pop(key, None)
        elif isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = changed(merged[key], value)
        else:
            merged[key] = value
    return merged


@dataclasses.dataclass(frozen=True)
class Row:
    """One bad input.

    Attributes:
        id: the test id.
        argv: the command line after `jdem`; "{name}" placeholders are filled from `Files.placeholders`
            ("{tmp}" is the row's own directory, "{config}" its config file).
        messages: regexes that stderr must match (re.search).
        config: the row's config file {tmp}/config.toml: changes to `base` (a dict) or raw TOML text (a str).
        base: "box" (`BOX_CONFIG`) or "ring" (`RING_CONFIG`) for a dict `config`.
        existing: files (placeholders) written before the command, with known bytes; they must be unchanged.
        output: the path (placeholder) the command would have written; it must not exist afterwards
            (unless it is one of `existing`).
        code: the expected exit code.
        one_line: whether the message must be a single line.
        executable: run the installed `jdem` script in a subprocess instead of `main`.
        needs: fixtures the row needs beyond the shared inputs (e.g. "finished_run").
    """

    id: str
    argv: tuple[str, ...]
    messages: tuple[str, ...]
    config: dict | str | None = None
    base: str = "box"
    existing: tuple[str, ...] = ()
    output: str | None = None
    code: int = EXIT_CONFIG_ERROR
    one_line: bool = True
    executable: bool = False
    needs: tuple[str, ...] = ()


def row(id: str, argv: str | tuple[str, ...], *messages: str, **options: Any) -> Row:
    """A `Row`; a str `argv` is split on spaces (placeholders hold no spaces)."""
    return Row(id, tuple(argv.split()) if isinstance(argv, str) else argv, messages, **options)


RUN = "run {config} --out {tmp}/out/run.h5"  # the run rows' command line; their output goes to {tmp}/out
RUN_OUT = "{tmp}/out/run.h5"
NUMBER = r"[-+.\de]+"

ROWS = [
    # --- jdem collide: options mapped onto the collision config ---
    row("collide-k1-equal-k2", "collide --k1-over-k2 1 --out {tmp}/c.csv",
        r"invalid --k1-over-k2 \(contact\.plastic_over_elastic\) = 1\.0: allowed > 0 and < 1$", output="{tmp}/c.csv"),
    row("collide-k1-above-k2", "collide --k1-over-k2 1.5 --out {tmp}/c.csv",
        r"invalid --k1-over-k2 \(contact\.plastic_over_elastic\) = 1\.5: allowed > 0 and < 1$", output="{tmp}/c.csv"),
    row("collide-negative-stiffness", "collide --k2 -500 --out {tmp}/c.csv",
        r"invalid --k2 \(contact\.elastic_stiffness_N_per_m\) = -500\.0: allowed > 0$", output="{tmp}/c.csv"),
    row("collide-negative-viscosity", "collide --gamma-n -0.1 --out {tmp}/c.csv",
        r"invalid --gamma-n \(contact\.normal_viscosity_kg_per_s\) = -0\.1: allowed >= 0$", output="{tmp}/c.csv"),
    row("collide-negative-adhesion-executable", "collide --kc-over-k2 -0.2 --out {tmp}/c.csv",
        r"invalid --kc-over-k2 \(contact\.adhesive_over_elastic\) = -0\.2: allowed >= 0$", output="{tmp}/c.csv",
        executable=True),
    row("collide-phi-f-zero", "collide --phi-f 0 --out {tmp}/c.csv",
        r"invalid --phi-f \(contact\.plastic_depth_ratio\) = 0\.0: allowed > 0 and < 1$", output="{tmp}/c.csv"),
    row("collide-phi-f-one", "collide --phi-f 1 --out {tmp}/c.csv",
        r"invalid --phi-f \(contact\.plastic_depth_ratio\) = 1\.0: allowed > 0 and < 1$", output="{tmp}/c.csv"),
    row("collide-dt-above-a-tenth-of-tc", "collide --dt 1e-4 --out {tmp}/c.csv",
        rf"invalid --dt \(time_step_s\) = 0\.0001: allowed 0 < time_step_s <= t_c/10 = {NUMBER} s \(t_c = {NUMBER} s\)$",
        output="{tmp}/c.csv"),
    row("collide-speed-not-a-number", "collide --v-rel fast --out {tmp}/c.csv",
        r"invalid --v-rel = 'fast': allowed a number$", output="{tmp}/c.csv"),
    row("collide-friction-nan", "collide --mu nan --out {tmp}/c.csv",
        r"invalid --mu \(contact\.friction_coefficient\) = nan: allowed a finite number, >= 0$", output="{tmp}/c.csv"),
    row("collide-grazing-impact", "collide --impact-angle 90 --out {tmp}/c.csv",
        r"invalid --impact-angle \(impact_angle_deg\) = 90\.0: allowed >= 0 and < 90$", output="{tmp}/c.csv"),
    row("collide-massless-radius", "collide --radius 1e-200 --out {tmp}/c.csv",
        r"invalid --radius \(radius_m\) = 1e-200: allowed a size whose spheres have a positive finite mass", output="{tmp}/c.csv"),
    row("collide-too-many-steps", "collide --duration 1e9 --out {tmp}/c.csv",
        r"invalid --duration \(duration_collision_times\) = 1000000000\.0: allowed at most 1000000 steps in all",
        output="{tmp}/c.csv"),
    row("collide-unknown-coulomb-reference", "collide --coulomb-reference mercury --out {tmp}/c.csv",
        r"invalid --coulomb-reference \(contact\.coulomb_reference\) = 'mercury': allowed one of 'repulsive_part', "
        r"'absolute_normal'$", output="{tmp}/c.csv"),
    row("collide-out-not-csv", "collide --out {tmp}/c.txt",
        r"invalid --out = '.*/c\.txt': allowed a file name ending in \.csv$", output="{tmp}/c.txt"),
    row("collide-existing-out", "collide --v-rel 0.1 --out {tmp}/c.csv",
        r"invalid --out = '.*/c\.csv': allowed a file that does not exist yet \(or pass --force to overwrite\)$",
        existing=("{tmp}/c.csv",)),
    # --- jdem run: the TOML config (unknown keys, types, ranges, physics), --set, --resume, outputs ---
    row("run-unknown-key", RUN,
        r"unknown key run\.duraton_s \(did you mean 'duration_s'\?\); known keys: duration_s, particle_count, ",
        config={"run": {"duraton_s": 1.0}}, output=RUN_OUT),
    row("run-unknown-section", RUN, r"unknown key partikles \(did you mean 'particles'\?\); known keys: run, box, ",
        config={"partikles": {}}, output=RUN_OUT),
    row("run-count-not-an-integer", RUN, r"invalid run\.particle_count = 'many': allowed an integer$",
        config={"run": {"particle_count": "many"}}, output=RUN_OUT),
    row("run-count-a-float", RUN, r"invalid run\.particle_count = 8\.5: allowed an integer$",
        config={"run": {"particle_count": 8.5}}, output=RUN_OUT),
    row("run-size-not-a-list", RUN, r"invalid box\.size_m = 0\.02: allowed a list of float$",
        config={"box": {"size_m": 0.02}}, output=RUN_OUT),
    row("run-section-not-a-table", RUN, r"invalid contact = 5: allowed a table \[contact\]$",
        config={"contact": 5}, output=RUN_OUT),
    row("run-periodic-not-a-bool", RUN, r"invalid box\.periodic\[1\] = 'no': allowed true or false$",
        config={"box": {"periodic": [True, "no", False]}}, output=RUN_OUT),
    row("run-zero-particles", RUN, r"invalid run\.particle_count = 0: allowed >= 1 and <= 2147483647$",
        config={"run": {"particle_count": 0}}, output=RUN_OUT),
    row("run-count-beyond-int32", RUN, r"invalid run\.particle_count = 2147483648: allowed >= 1 and <= 2147483647$",
        config={"run": {"particle_count": 2**31}}, output=RUN_OUT),
    row("run-k1-equal-k2", RUN, r"invalid contact\.plastic_over_elastic = 1\.0: allowed > 0 and < 1$",
        config={"contact": {"plastic_over_elastic": 1.0}}, output=RUN_OUT),
    row("run-k1-above-k2", RUN, r"invalid contact\.plastic_over_elastic = 1\.5: allowed > 0 and < 1$",
        config={"contact": {"plastic_over_elastic": 1.5}}, output=RUN_OUT),
    row("run-negative-stiffness", RUN, r"invalid contact\.elastic_stiffness_N_per_m = -500\.0: allowed > 0$",
        config={"contact": {"elastic_stiffness_N_per_m": -500.0}}, output=RUN_OUT),
    row("run-negative-tangential-stiffness", RUN, r"invalid contact\.tangential_over_elastic = -0\.04: allowed >= 0$",
        config={"contact": {"tangential_over_elastic": -0.04}}, output=RUN_OUT),
    row("run-negative-viscosity", RUN, r"invalid contact\.normal_viscosity_kg_per_s = -0\.002: allowed >= 0$",
        config={"contact": {"normal_viscosity_kg_per_s": -0.002}}, output=RUN_OUT),
    row("run-over-damped", RUN,
        rf"invalid normal_viscosity_kg_per_s = 10\.0: allowed < 2 sqrt\(k2 m_red\) = {NUMBER} \(the contact is over-damped\)$",
        config={"contact": {"normal_viscosity_kg_per_s": 10.0}}, output=RUN_OUT),
    row("run-phi-f-zero", RUN, r"invalid contact\.plastic_depth_ratio = 0\.0: allowed > 0 and < 1$",
        config={"contact": {"plastic_depth_ratio": 0.0}}, output=RUN_OUT),
    row("run-phi-f-one", RUN, r"invalid contact\.plastic_depth_ratio = 1\.0: allowed > 0 and < 1$",
        config={"contact": {"plastic_depth_ratio": 1.0}}, output=RUN_OUT),
    row("run-dt-above-a-tenth-of-tc", RUN,
        r"invalid run\.time_step_s = 0\.0001: allowed 0 < run\.time_step_s <= t_c/10 = 1\.807e-05 s \(t_c = 0\.0001807 s\)$",
        config={"run": {"time_step_s": 1e-4}}, output=RUN_OUT),
    row("run-infinite-duration", RUN, r"invalid run\.duration_s = inf: allowed a finite number, > 0$",
        config='[run]\nduration_s = inf\nparticle_count = 8\n[box]\nsize_m = [0.012, 0.012, 0.03]\n', output=RUN_OUT),
    row("run-missing-duration", RUN, r"invalid run\.duration_s = None: allowed a value \(this key is required\)$",
        config={"run": {"duration_s": DELETE}}, output=RUN_OUT),
    row("run-duration-below-one-step", RUN, r"invalid run\.duration_s = 1e-09: allowed >= one time step \(4e-06 s\)$",
        config={"run": {"duration_s": 1e-9}}, output=RUN_OUT),
    row("run-float-beyond-the-float-range", RUN, r"invalid contact\.elastic_stiffness_N_per_m = 1000+: allowed a finite number$",
        config="[run]\nduration_s = 4e-4\n[contact]\nelastic_stiffness_N_per_m = 1" + "0" * 400 + "\n", output=RUN_OUT),
    row("run-massless-particles", RUN,
        r"invalid particles\.mean_radius_m = 1e-200: allowed a size whose spheres have a positive finite mass",
        config={"particles": {"mean_radius_m": 1e-200}}, output=RUN_OUT),
    row("run-unknown-precision", RUN, r"invalid run\.precision = 'float16': allowed one of 'float64', 'float32'$",
        config={"run": {"precision": "float16"}}, output=RUN_OUT),
    row("run-particles-do-not-fit-the-box", RUN,
        rf"invalid particle count = 5000: allowed <= 81 lattice sites in the box \(a height of at least {NUMBER} m is needed\)$",
        config={"run": {"particle_count": 5000}}, output=RUN_OUT),
    row("run-box-narrower-than-a-particle", RUN,
        rf"invalid box\.size_m = \[0\.002, 0\.012, 0\.03\]: allowed >= one lattice spacing 2 a_max \(1 \+ gap\) = {NUMBER} m "
        r"along x and y$",
        config={"box": {"size_m": [0.002, 0.012, 0.03], "periodic": [False, True, False]}}, output=RUN_OUT),
    row("run-periodic-axis-too-short", RUN,
        rf"invalid periodic extent along x = 0\.006: allowed >= 3 contact-list cutoffs = {NUMBER} m",
        config={"box": {"size_m": [0.006, 0.012, 0.03]}}, output=RUN_OUT),
    row("run-wall-on-a-periodic-axis", RUN, r"invalid box\.walls = \['x-'\]: allowed no wall on a periodic axis \(x- is periodic\)$",
        config={"box": {"walls": ["x-"]}}, output=RUN_OUT),
    row("run-unknown-scenario", RUN, r"invalid scenario = 'ring': allowed one of 'box', 'ring_cell', 'shear_tester'$",
        config={"scenario": "ring"}, output=RUN_OUT),
    row("run-scenario-not-a-string", RUN, r"invalid scenario = \['box'\]: allowed one of 'box', 'ring_cell', 'shear_tester'$",
        config={"scenario": ["box"]}, output=RUN_OUT),
    row("run-linear-law-with-adhesion", RUN, r"invalid contact\.adhesive_over_elastic = 0\.2: allowed 0 for model = 'linear'$",
        config={"contact": {"model": "linear"}}, output=RUN_OUT),
    row("run-ring-sector-too-narrow", RUN,
        rf"invalid ring\.sector_angle_deg = 1\.0: allowed a sector whose inner arc is >= 2 contact-list cutoffs = {NUMBER} m",
        config={"ring": {"sector_angle_deg": 1.0}}, base="ring", output=RUN_OUT),
    row("run-ring-particles-do-not-fit-the-cell", RUN,
        r"invalid ring\.outer_radius_m = 0\.053: allowed a cell with room for one lattice site",
        config={"ring": {"inner_radius_m": 0.05, "split_radius_m": 0.0515, "outer_radius_m": 0.053}}, base="ring",
        output=RUN_OUT),
    row("run-ring-split-outside", RUN,
        r"invalid ring\.split_radius_m = 0\.2: allowed inner_radius_m \(0\.01467\) < split_radius_m < outer_radius_m \(0\.11\)$",
        config={"ring": {"split_radius_m": 0.2}}, base="ring", output=RUN_OUT),
    row("run-ring-scaled-up", RUN, r"invalid ring\.length_scale = 1\.5: allowed > 0 and <= 1$",
        config={"ring": {"length_scale": 1.5}}, base="ring", output=RUN_OUT),
    row("run-ring-with-a-box-section", RUN, r"unknown key box; known keys: run, ring, filling, particles, contact, ",
        config={"box": {}}, base="ring", output=RUN_OUT),
    row("run-toml-syntax-error", RUN, r"invalid config = '.*config\.toml': allowed valid TOML \(.+ \(at line 1, column 5\)\)$",
        config="[run\nduration_s = 1\n", output=RUN_OUT),
    row("run-missing-config", "run {tmp}/absent.toml --out {tmp}/out/run.h5",
        r"invalid config = '.*absent\.toml': allowed an existing TOML file$", output=RUN_OUT),
    row("run-binary-config", "run {ring} --out {tmp}/out/run.h5",
        r"invalid config = '.*ring\.h5': allowed a UTF-8 TOML text file \(invalid start byte at byte 0\)$", output=RUN_OUT),
    row("run-config-is-a-directory", "run {tmp} --out {tmp}/out/run.h5",
        r"invalid config = '.*': allowed a readable TOML file \(Is a directory\)$", output=RUN_OUT),
    row("run-set-without-value", RUN + " --set run.seed",
        r"invalid --set = 'run\.seed': allowed KEY=VALUE with a dotted key, e\.g\. contact\.adhesive_over_elastic=0\.2$",
        config={}, output=RUN_OUT),
    row("run-set-empty-key-part", RUN + " --set run..seed=1", r"invalid --set = 'run\.\.seed=1': allowed KEY=VALUE",
        config={}, output=RUN_OUT),
    row("run-set-unknown-key", RUN + " --set contact.adhesive_over_elastc=0.1",
        r"unknown key contact\.adhesive_over_elastc \(did you mean 'adhesive_over_elastic'\?\)", config={}, output=RUN_OUT),
    row("run-set-wrong-type", RUN + " --set run.particle_count=abc", r"invalid run\.particle_count = 'abc': allowed an integer$",
        config={}, output=RUN_OUT),
    row("run-set-k1-equal-k2", RUN + " --set contact.plastic_over_elastic=1",
        r"invalid contact\.plastic_over_elastic = 1\.0: allowed > 0 and < 1$", config={}, output=RUN_OUT),
    row("run-set-inside-a-value", RUN + " --set run.duration_s.x=1",
        r"invalid --set = 'run\.duration_s\.x=1': allowed a key inside a table \(run\.duration_s is not a table\)$",
        config={}, output=RUN_OUT),
    row("run-until-without-resume", RUN + " --until 1",
        r"--until extends an existing run: use it with --resume \(a new run takes its duration from run\.duration_s, "
        r"e\.g\. --set run\.duration_s=1\)$", config={}, output=RUN_OUT),
    row("run-until-negative", RUN + " --resume --until -1", r"invalid --until = -1\.0: allowed > 0 s, the run's new end time$",
        config={}, output=RUN_OUT),
    row("run-resume-without-checkpoint", RUN + " --resume",
        r"--resume: no checkpoint .*/out/run\.checkpoint\.h5 to resume from", config={}, output=RUN_OUT),
    row("run-resume-with-another-config", "run {finished_config} --out {finished} --resume --set run.seed=4",
        r"the config differs from the run's \(a resumed run must use the same config\):\n  run\.seed: 3 in the run, "
        r"4 in the config$", one_line=False, needs=("finished_run",)),
    row("run-resume-until-before-the-end", "run {finished_config} --out {finished} --resume --until 2e-4",
        r"the run is already at t = 0\.0004 s \(step 100\), beyond the asked end t = 0\.0002 s \(50 steps\): "
        r"a run can be extended, not shortened$", needs=("finished_run",)),
    row("run-existing-output-without-force", RUN,
        r"output exists: .*/out/run\.h5 \(use --force to overwrite or --resume to continue\)$",
        config={}, existing=(RUN_OUT,)),
    row("run-out-not-h5", "run {config} --out {tmp}/out/run.xdmf",
        r"invalid --out = '.*/out/run\.xdmf': allowed a file name ending in \.h5$", config={}, output="{tmp}/out/run.xdmf"),
    row("run-without-out", "run {config}",
        r"invalid --out = None: allowed a run file \(\.h5\) to write \(required unless --estimate\)$", config={}),
    row("run-resume-and-force", RUN + " --resume --force", r"jdem run: error: argument --force: not allowed with argument --resume$",
        config={}, one_line=False, output=RUN_OUT),
    # --- jdem export ---
    row("export-missing-run", "export {tmp}/absent.h5", r"error: .*/absent\.h5: no such file$", output="{tmp}/absent.xdmf"),
    row("export-not-hdf5", "export {not_hdf5} --xdmf {tmp}/view.xdmf",
        r"error: .*/not_hdf5\.h5: not a readable HDF5 file \(truncated or corrupt\?\): .*file signature not found",
        output="{tmp}/view.xdmf"),
    row("export-truncated", "export {truncated} --xdmf {tmp}/view.xdmf",
        r"error: .*/truncated\.h5: not a readable HDF5 file \(truncated or corrupt\?\): .*truncated file", output="{tmp}/view.xdmf"),
    row("export-existing-sidecar", "export {ring} --xdmf {tmp}/view.xdmf", r"error: .*/view\.xdmf exists \(use --force to overwrite\)$",
        existing=("{tmp}/view.xdmf",)),
    row("export-sidecar-not-xdmf", "export {ring} --xdmf {tmp}/view.txt",
        r"invalid --xdmf = '.*/view\.txt': allowed a file name ending in \.xdmf$", output="{tmp}/view.txt"),
    row("export-sidecar-in-a-missing-folder", "export {ring} --xdmf {tmp}/missing/view.xdmf",
        r"invalid --xdmf = '.*/missing/view\.xdmf': allowed a file in an existing directory$"),
    # --- jdem snapshot ---
    row("snapshot-missing-run", "snapshot {tmp}/absent.h5 --plot {tmp}/v.png", r"error: .*/absent\.h5: no such file$",
        output="{tmp}/v.png"),
    row("snapshot-truncated", "snapshot {truncated} --plot {tmp}/v.png", r"error: .*/truncated\.h5: not a readable HDF5 file",
        output="{tmp}/v.png"),
    row("snapshot-box-run", "snapshot {box} --plot {tmp}/v.png", r"error: .*/box\.h5 is a 'box' run, not a ring-cell run$",
        output="{tmp}/v.png"),
    row("snapshot-recorded-config-not-toml", "snapshot {garbled} --plot {tmp}/v.png",
        r"error: .*/garbled\.h5: its recorded config \(config_toml\) is not valid TOML \(.*\(at line 1, column 6\)\)$",
        output="{tmp}/v.png"),
    row("snapshot-index-outside", "snapshot {ring} --index 11 --plot {tmp}/v.png",
        r"invalid --index = 11: allowed 0 to 10 \(the run has 11 snapshots\)$", output="{tmp}/v.png"),
    row("snapshot-time-outside", "snapshot {ring} --time 1.5 --plot {tmp}/v.png",
        r"invalid --time = 1\.5: allowed a time within the run, 0 to 1 s \(11 snapshots\)$", output="{tmp}/v.png"),
    row("snapshot-average-over-nan", "snapshot {ring} --average-over nan --plot {tmp}/v.png",
        r"invalid --average-over = nan: allowed >= 0 s$", output="{tmp}/v.png"),
    row("snapshot-decreasing-classes", "snapshot {ring} --classes-mm-per-s 4,2,1 --plot {tmp}/v.png",
        r"invalid --classes-mm-per-s = '4,2,1': allowed three increasing positive limits, e\.g\. 0\.5,2,4$", output="{tmp}/v.png"),
    row("snapshot-plot-not-png", "snapshot {ring} --plot {tmp}/v.jpg", r"invalid --plot = '.*/v\.jpg': allowed a file name ending in \.png$",
        output="{tmp}/v.jpg"),
    row("snapshot-index-not-an-integer", "snapshot {ring} --index abc --plot {tmp}/v.png",
        r"jdem snapshot: error: argument --index: invalid int value: 'abc'$", one_line=False, output="{tmp}/v.png"),
    # --- jdem profile ---
    row("profile-negative-bin-width", "profile {ring} --bin-width -0.001 --out {tmp}/p.csv",
        r"invalid --bin-width = -0\.001: allowed > 0 and < 0\.016 m$", output="{tmp}/p.csv"),
    row("profile-slice-thicker-than-the-bed", "profile {ring} --slice-thickness 1 --out {tmp}/p.csv",
        rf"invalid --slice-thickness = 1\.0: allowed > 0 and < {NUMBER} m$", output="{tmp}/p.csv"),
    row("profile-heights-not-numbers", "profile {ring} --heights two --out {tmp}/p.csv",
        r"invalid --heights = 'two': allowed comma-separated numbers, e\.g\. 0\.5,2,4$", output="{tmp}/p.csv"),
    row("profile-height-above-the-bed", "profile {ring} --heights 0.05 --out {tmp}/p.csv",
        rf"invalid --heights = '0\.05': allowed heights \(m\) in \(0, H\], H = {NUMBER} m the measured filling height$",
        output="{tmp}/p.csv"),
    row("profile-start-after-the-run", "profile {ring} --from 7 --out {tmp}/p.csv",
        r"invalid --from = 7\.0: allowed a time within the run, 0 to 1 s \(11 snapshots\)$", output="{tmp}/p.csv"),
    row("profile-not-hdf5", "profile {not_hdf5} --out {tmp}/p.csv", r"not_hdf5\.h5: not a readable HDF5 file", output="{tmp}/p.csv"),
    row("profile-recorded-config-unknown-key", "profile {unknown_key} --out {tmp}/p.csv",
        r"error: .*/unknown_key\.h5: its recorded config is not one this jdem reads \(unknown key run\.foo; known keys: ",
        output="{tmp}/p.csv"),
    row("profile-out-not-csv", "profile {ring} --out {tmp}/p.txt", r"invalid --out = '.*/p\.txt': allowed a file name ending in \.csv$",
        output="{tmp}/p.txt"),
    # --- jdem fields ---
    row("fields-window-reversed", "fields {ring} --from 1 --to 0.5 --out {tmp}/f.h5", r"invalid --to = 0\.5: allowed >= --from \(1 s\)$",
        output="{tmp}/f.h5"),
    row("fields-negative-width", "fields {ring} --from 0 --width=-1e-3 --out {tmp}/f.h5",
        r"invalid --width = -0\.001: allowed a standard deviation > 0 \(m\)$", output="{tmp}/f.h5"),
    row("fields-bin-larger-than-the-cell", "fields {ring} --from 0 --bin-size 0.5 --out {tmp}/f.h5",
        r"invalid --bin-size = 0\.5: allowed > 0 and <= Ro - Ri = 0\.016 m$", output="{tmp}/f.h5"),
    row("fields-zero-radial-bins", "fields {ring} --from 0 --radial-bins 0 --height-bins 3 --out {tmp}/f.h5",
        r"invalid --radial-bins = 0: allowed a number of bins >= 1$", output="{tmp}/f.h5"),
    row("fields-radial-bins-alone", "fields {ring} --from 0 --radial-bins 4 --out {tmp}/f.h5",
        r"invalid --height-bins = None: allowed a number of bins >= 1 \(it goes with --radial-bins\)$", output="{tmp}/f.h5"),
    row("fields-window-without-snapshots", "fields {ring} --from 5 --out {tmp}/f.h5",
        r"no snapshots in the window --from 5 s: the run has 0 to 1 s \(11 snapshots\)$", output="{tmp}/f.h5"),
    row("fields-truncated", "fields {truncated} --from 0 --out {tmp}/f.h5", r"truncated\.h5: not a readable HDF5 file",
        output="{tmp}/f.h5"),
    row("fields-unknown-kernel", "fields {ring} --from 0 --kernel lucy --out {tmp}/f.h5",
        r"jdem fields: error: argument --kernel: invalid choice: 'lucy' \(choose from '?bin'?, '?gaussian'?\)$",
        one_line=False, output="{tmp}/f.h5"),
    row("fields-out-is-the-run-file", "fields {ring} --from 0 --out {ring} --force",
        r"invalid --out = '.*/ring\.h5': allowed a file other than the run file$"),
    row("fields-run-without-recorded-config", "fields {no_config} --from 0 --out {tmp}/f.h5",
        r"error: .*/no_config\.h5: lacks the attribute\(s\) config_toml that every run file records$", output="{tmp}/f.h5"),
    row("fields-existing-out", "fields {ring} --from 0 --out {tmp}/f.h5",
        r"invalid --out = '.*/f\.h5': allowed a file that does not exist yet \(or pass --force to overwrite\)$",
        existing=("{tmp}/f.h5",)),
    # --- jdem locus ---
    row("locus-missing-fields", "locus {tmp}/absent.h5 --out {tmp}/l.csv", r"error: .*/absent\.h5: no such file$", output="{tmp}/l.csv"),
    row("locus-run-file-not-fields", "locus {ring} --out {tmp}/l.csv",
        r"error: .*/ring\.h5: not a jdem-fields file \(format attribute is 'jdem-run'\)$", output="{tmp}/l.csv"),
    row("locus-k1-above-k2", "locus {fields} --k1-over-k2 1.5 --out {tmp}/l.csv", r"invalid --k1-over-k2 = 1\.5: allowed 0 < k1/k2 <= 1$",
        output="{tmp}/l.csv"),
    row("locus-zero-pressure-scale", "locus {fields} --pressure-scale 0 --out {tmp}/l.csv",
        r"invalid --pressure-scale = 0\.0: allowed a finite number > 0$", output="{tmp}/l.csv"),
    row("locus-negative-strain-rate", "locus {fields} --min-strain-rate=-1 --out {tmp}/l.csv",
        r"invalid --min-strain-rate = -1\.0: allowed a finite number >= 0$", output="{tmp}/l.csv"),
    row("locus-no-bin-qualifies", "locus {fields} --min-strain-rate 10 --out {tmp}/l.csv",
        r"no bin on the locus: 0 of 4 bins qualified .* at strain rate >= 10 1/s; the largest strain rate is 0\.2 1/s "
        r"\(lower --min-strain-rate\)$", output="{tmp}/l.csv"),
    row("locus-recorded-config-not-toml", "locus {garbled_fields} --out {tmp}/l.csv",
        r"error: .*/garbled_fields\.h5: its recorded config \(config_toml\) is not valid TOML", output="{tmp}/l.csv"),
    row("locus-plot-not-png", "locus {fields} --plot {tmp}/l.pdf", r"invalid --plot = '.*/l\.pdf': allowed a file name ending in \.png$",
        output="{tmp}/l.pdf"),
    # --- jdem contacts ---
    row("contacts-reversed-range-executable", "contacts {ring} --r 0.08:0.07 --z 3e-3 --plot {tmp}/k.png",
        r"invalid --r = '0\.08:0\.07': allowed a range R0:R1 in m with 0 <= R0 < R1$", output="{tmp}/k.png", executable=True),
    row("contacts-range-without-colon", "contacts {ring} --r 0.019 --z 3e-3 --plot {tmp}/k.png",
        r"invalid --r = '0\.019': allowed a range R0:R1 in m, e\.g\. 0\.075:0\.080$", output="{tmp}/k.png"),
    row("contacts-range-to-infinity", "contacts {ring} --r 0.01:inf --z 3e-3 --plot {tmp}/k.png",
        r"invalid --r = '0\.01:inf': allowed a range R0:R1 in m with 0 <= R0 < R1$", output="{tmp}/k.png"),
    row("contacts-heights-not-numbers", "contacts {ring} --r 0.01:0.02 --z 3e-3,x --plot {tmp}/k.png",
        r"invalid --z = '3e-3,x': allowed comma-separated numbers, e\.g\. 0\.5,2,4$", output="{tmp}/k.png"),
    row("contacts-negative-height", "contacts {ring} --r 0.01:0.02 --z=-1e-3 --plot {tmp}/k.png",
        r"invalid --z = '-1e-3': allowed heights >= 0 \(m\) above the bottom$", output="{tmp}/k.png"),
    row("contacts-height-nan", "contacts {ring} --r 0.01:0.02 --z nan --plot {tmp}/k.png",
        r"invalid --z = 'nan': allowed finite numbers$", output="{tmp}/k.png"),
    row("contacts-negative-slice", "contacts {ring} --r 0.01:0.02 --z 3e-3 --dz -0.001 --plot {tmp}/k.png",
        r"invalid --dz = -0\.001: allowed a slice thickness > 0 \(m\)$", output="{tmp}/k.png"),
    row("contacts-overlapping-slices", "contacts {ring} --r 0.01:0.02 --z 3e-3,6e-3 --dz 4e-3 --plot {tmp}/k.png",
        r"invalid --dz = 0\.004: allowed at most the smallest spacing of the --z heights \(0\.003 m\), so that slices do not overlap$",
        output="{tmp}/k.png"),
    row("contacts-truncated", "contacts {truncated} --r 0.01:0.02 --z 3e-3 --plot {tmp}/k.png",
        r"truncated\.h5: not a readable HDF5 file", output="{tmp}/k.png"),
    row("contacts-box-run", "contacts {box} --r 0.01:0.02 --z 3e-3 --plot {tmp}/k.png",
        r"error: .*/box\.h5 is a 'box' run, not a ring-cell run$", output="{tmp}/k.png"),
    row("contacts-start-after-the-run", "contacts {ring} --r 0.01:0.02 --z 3e-3 --from 5 --plot {tmp}/k.png",
        r"invalid --from = 5\.0: allowed a time within the run, 0 to 1 s \(11 snapshots\)$", output="{tmp}/k.png"),
    row("contacts-none-in-range", "contacts {ring} --r 0.011:0.012 --z 3e-3 --plot {tmp}/k.png",
        r"no contacts with contact points at 11 <= r <= 12 mm within \+-1 mm of each height in 1 snapshot\(s\) "
        r"\(the cell: 0\.01 <= r <= 0\.026 m\)$", output="{tmp}/k.png"),
    row("contacts-existing-plot", "contacts {ring} --r 0.01:0.02 --z 3e-3 --plot {tmp}/k.png",
        r"invalid --plot = '.*/k\.png': allowed a file that does not exist yet \(or pass --force to overwrite\)$",
        existing=("{tmp}/k.png",)),
]


def synthetic_fields_file(path: Path, config_toml: str | None = None) -> Path:
    """A 2 × 2 fields file of the synthetic ring run: every bin occupied, strain rates 0.05 to 0.2 1/s; it records
    the run's config, or `config_toml`."""
    shape = (2, 2)
    arrays: dict[str, np.ndarray] = {
        "radius_m": np.array([0.014, 0.022]),
        "height_m": np.array([0.003, 0.009]),
        "snapshot_count": np.asarray(3.0),
        "occupied": np.ones(shape, bool),
        "strain_rate_valid": np.ones(shape, bool),
        "strain_rate_per_s": np.array([[0.05, 0.1], [0.15, 0.2]]),
        "pressure_Pa": np.array([[50.0, 100.0], [150.0, 200.0]]),
    }
    for name in FIELD_UNITS:
        if name not in arrays:
            trailing = (3,) if name == "velocity_m_per_s" else (3, 3) if name.startswith("stress_") else ()
            arrays[name] = np.zeros(shape + trailing)
    setup = AveragingSetup(
        run_file="ring.h5", run_id="synthetic", scenario="ring_cell",
        config_toml=canonical_config_toml(parse_config(RING_TABLE)) if config_toml is None else config_toml,
        window_from_s=0.5, window_to_s=math.inf, snapshot_times_s=np.array([0.5, 0.75, 1.0]),
        sector_angle_rad=math.radians(60.0), radial_edges_m=np.array([0.010, 0.018, 0.026]),
        height_edges_m=np.array([0.0, 0.006, 0.012]), kernel="bin", kernel_radial_width_m=0.0, kernel_height_width_m=0.0,
        wall_inner_radius_m=0.010, wall_outer_radius_m=0.026, wall_bottom_m=0.0, include_tangential=True,
        occupied_volume_fraction=0.01,
    )
    return write_fields(path, setup, ToroidalFields(**arrays))


@dataclasses.dataclass(frozen=True)
class Files:
    """The shared input files (read by many rows, never written) and the directories that hold them."""

    directory: Path
    placeholders: dict[str, str]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Files:
    """The inputs by placeholder: {ring} a synthetic ring-cell run (11 snapshots, 0 to 1 s, no contacts), {box} a
    box run, {truncated} the first half of {ring}, {not_hdf5} a text file, {fields} a fields file, {garbled_fields}
    one whose recorded config is not TOML, and copies of {ring} whose recorded config is {garbled} (not TOML),
    has an {unknown_key} or is missing ({no_config})."""
    directory = tmp_path_factory.mktemp("inputs")
    ring = directory / "ring.h5"
    write_ring_run(ring, SNAPSHOT_TIMES_S, free_count=300)
    box = directory / "box.h5"
    write_ring_run(box, SNAPSHOT_TIMES_S[:2], free_count=8, table=BOX_TABLE)
    truncated = directory / "truncated.h5"
    data = ring.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    not_hdf5 = directory / "not_hdf5.h5"
    not_hdf5.write_text("this is not an HDF5 file\n")
    fields = synthetic_fields_file(directory / "fields.h5")
    garbled_fields = synthetic_fields_file(directory / "garbled_fields.h5", config_toml="[run\nduration_s = 1\n")
    recorded = {"garbled": "[ring\nx = 1\n", "unknown_key": 'scenario = "ring_cell"\n[run]\nduration_s = 1.0\nfoo = 1\n'}
    for name, text in [*recorded.items(), ("no_config", None)]:  # run files whose recorded config is broken
        shutil.copy(ring, directory / f"{name}.h5")
        with h5py.File(directory / f"{name}.h5", "r+") as handle:
            if text is None:
                del handle.attrs["config_toml"]
            else:
                handle.attrs["config_toml"] = text
    placeholders = {"ring": ring, "box": box, "truncated": truncated, "not_hdf5": not_hdf5, "fields": fields,
                    "garbled_fields": garbled_fields} | {name: directory / f"{name}.h5" for name in [*recorded, "no_config"]}
    return Files(directory, {name: str(path) for name, path in placeholders.items()})


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """A complete tiny box run (one chunk of 100 steps), for the `--resume` rows."""
    directory = tmp_path_factory.mktemp("finished")
    config = directory / "config.toml"
    config.write_text(tomli_w.dumps(BOX_CONFIG))
    out = directory / "run.h5"
    assert main(["run", str(config), "--out", str(out), "--no-progress"]) == 0
    return {"finished": str(out), "finished_config": str(config)}


def tree(directory: Path) -> dict[str, bytes | None]:
    """Every path under `directory` (relative) with its bytes (None for a folder)."""
    return {
        str(path.relative_to(directory)): None if path.is_dir() else path.read_bytes()
        for path in sorted(directory.rglob("*"))
    }


def jdem_command() -> list[str]:
    """The installed `jdem` script beside this interpreter (what a shell runs), else `python -m jdem`."""
    script = Path(sys.executable).with_name("jdem")
    return [str(script)] if script.exists() else [sys.executable, "-m", "jdem"]


def run_row(argv: list[str], executable: bool, capsys: pytest.CaptureFixture[str], cache: Path) -> tuple[int, str]:
    """(exit code, stderr) of `jdem argv`, in-process or as the installed script."""
    if executable:
        environment = os.environ | {"XDG_CACHE_HOME": str(cache)}
        result = subprocess.run(jdem_command() + argv, capture_output=True, text=True, timeout=180, env=environment)
        assert "Traceback" not in result.stderr, result.stderr
        return result.returncode, result.stderr
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exit:  # argparse's usage errors
        code = exit.code
    return code, capsys.readouterr().err


def test_the_table_holds_distinct_bad_inputs() -> None:
    ids = [r.id for r in ROWS]
    inputs = [(r.argv, repr(r.config), r.base, r.existing) for r in ROWS]
    assert len(set(ids)) == len(ids) and len(set(inputs)) == len(inputs) >= 45
    commands = {r.argv[0] for r in ROWS}
    assert commands == {"collide", "run", "export", "snapshot", "profile", "fields", "locus", "contacts"}
    assert sum(r.executable for r in ROWS) >= 1


@pytest.mark.parametrize("bad", ROWS, ids=[r.id for r in ROWS])
def test_a_bad_input_exits_2_with_a_message_naming_it_and_writes_nothing(
    bad: Row, files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
) -> None:
    placeholders = dict(files.placeholders, tmp=str(tmp_path), config=str(tmp_path / "config.toml"))
    watched = [files.directory]
    for name in bad.needs:
        values = request.getfixturevalue(name)
        placeholders |= values
        watched.append(Path(next(iter(values.values()))).parent)
    if bad.config is not None:
        base = BOX_CONFIG if bad.base == "box" else RING_CONFIG
        text = bad.config if isinstance(bad.config, str) else tomli_w.dumps(changed(base, bad.config))
        (tmp_path / "config.toml").write_text(text)
    for index, existing in enumerate(bad.existing):
        path = Path(existing.format(**placeholders))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(f"an existing file {index}, to be kept as it is\n".encode())
    cache = tmp_path / "cache"  # where a ring cell's filling would be cached
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache))
    # matplotlib's font cache (written where matplotlib is first imported in this process) is not the command's output
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path_factory.mktemp("matplotlib")))
    before = [tree(tmp_path)] + [tree(directory) for directory in watched]

    argv = [argument.format(**placeholders) for argument in bad.argv]
    code, error = run_row(argv, bad.executable, capsys, cache)

    assert code == bad.code, error
    lines = error.rstrip("\n").split("\n")
    assert error.endswith("\n") and f"jdem {argv[0]}: error: " in error, error
    if bad.one_line:
        assert len(lines) == 1 and lines[0].startswith(f"jdem {argv[0]}: error: "), error
    for pattern in bad.messages:
        assert re.search(pattern, error.rstrip("\n"), re.MULTILINE), f"{pattern!r} not in {error!r}"
    assert [tree(tmp_path)] + [tree(directory) for directory in watched] == before, "a file was written or changed"
    if bad.output is not None:
        assert not Path(bad.output.format(**placeholders)).exists()
    assert not cache.exists()
