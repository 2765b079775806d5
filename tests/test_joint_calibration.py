"""`jdem calibrate` against several targets of several kinds: a termination locus on the small ring cell, and a
yield locus and a bulk density on the small tester, in one objective; its report names every target, a resume
continues bit for bit, a calibration against the tester's data alone needs no ring cell, and a target without
its cell is refused naming the option."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from calibration.identifiability import POOR_FIT_LOSS
from jdem.cli import main
from jdem.runs.csv_files import YIELD_LOCUS_CSV_COLUMNS
from jdem.runs.run_file import differing_datasets
from jdem.scenarios import parse_config, shear_tester
from small_ring import sheared_small_ring
from small_tester import small_tester_table

START_STEPS = 600
WINDOW_STEPS = 500  # the calibration tests' windows (tests/test_calibration_loop.py): compiled once in the suite's cache


@pytest.fixture(scope="module")
def cells(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("joint")
    config, run = sheared_small_ring(folder, START_STEPS)
    fill = folder / "tester_fill.npz"
    table = small_tester_table(fill)
    shear_tester.build(parse_config(table), show_progress=False)
    tester = folder / "tester.toml"
    tester.write_text(tomli_w.dumps(table))
    locus = folder / "locus.csv"
    pressure = np.linspace(10.0, 300.0, 10)
    locus.write_text("pressure_Pa,shear_stress_Pa\n" + "".join(f"{p:.6g},{0.3 * p + 5.0:.6g}\n" for p in pressure))
    yield_locus = folder / "yield.csv"
    rows = [[1, 300.0, 1.0, 160.0, 8.0, 100.0, 1.0, 90.0, 9.0, 1250.0, 12.0, 1, 0.006],
            [2, 301.0, 1.0, 158.0, 8.0, 200.0, 1.0, 130.0, 10.0, 1252.0, 12.0, 1, 0.006]]
    yield_locus.write_text(",".join(YIELD_LOCUS_CSV_COLUMNS) + "\n" + "".join(",".join(map(str, row)) + "\n" for row in rows))
    density = folder / "density.csv"
    density.write_text("consolidation_stress_Pa,bulk_density_kg_per_m3\n150,1200\n")
    return {"config": config, "checkpoint": run.with_suffix(".checkpoint.h5"), "tester": tester, "locus": locus,
            "yield": yield_locus, "density": density, "cache": folder / "starts"}


def _calibrate(cells: dict[str, Path], out: Path, targets: tuple[str, ...], *extra: str, ring: bool = True, tester: bool = True,
               sample_checks: int = 0) -> int:
    arguments = ["calibrate", "--out", str(out), "--no-progress", "--start", "kc_over_k2=0.2,mu=0.3", "--iterations", "2",
                 "--profile-windows", "1", "--tester-relaxation", "0.001", "--tester-window-steps", "100",
                 "--sample-checks", str(sample_checks), "--cache", str(cells["cache"])]
    for name in targets:
        arguments += ["--target", str(cells[name])]
    if ring:
        arguments += ["--config", str(cells["config"]), "--start-checkpoint", str(cells["checkpoint"]), "--window-steps", str(WINDOW_STEPS),
                      "--steps-per-frame", "50", "--relaxation-windows", "1", "--measured-windows", "1"]
    if tester:
        arguments += ["--tester-config", str(cells["tester"])]
    return main([*arguments, *extra])


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
def test_a_locus_a_yield_locus_and_a_density_calibrate_together_and_resume_bit_for_bit(cells: dict[str, Path], tmp_path: Path, capsys) -> None:
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    everything = ("locus", "yield", "density")
    assert _calibrate(cells, straight, everything, "--iterations", "3", sample_checks=1) == 0  # 3: the design moves both parameters
    document = json.loads((straight / "result.json").read_text())
    between = document["identifiability"]["sample_check"]  # the cells at the estimate on their own sample and on the next seeds' fills
    ring_seed = parse_config(tomllib.loads(cells["config"].read_text())).run.seed
    tester_seed = parse_config(tomllib.loads(cells["tester"].read_text())).run.seed
    assert between["samples"] == ["own sample", f"ring cell seed {ring_seed + 1}, tester seed {tester_seed + 1}"] and between["degrees_of_freedom"] == 1
    shifts = np.array(between["shifts_z"])
    np.testing.assert_allclose(shifts.sum(axis=0), 0.0, atol=1e-12)  # about the samples' mean
    np.testing.assert_allclose(between["covariance_z"], 2.0 * np.outer(shifts[0], shifts[0]), rtol=1e-9, atol=1e-15)
    assert document["sample_particle_steps"] == between["particle_steps"] > 0 and document["sample_run_equivalents"] > 0.0
    for key, index in (("adhesive_over_elastic", 0), ("friction_coefficient", 1)):
        parts = document[key]
        loop = max(parts["gauss_newton_error"], parts["spread_error"], parts["profile_error"])
        factor = parts["value"] if index == 0 else parts["value"] * (1.0 - parts["value"])
        assert parts["sample_error"] == pytest.approx(factor * math.sqrt(between["covariance_z"][index][index]), rel=1e-9)
        assert parts["standard_error"] == pytest.approx(math.hypot(loop, parts["sample_error"]), rel=1e-12)
    assert document["identifiability"]["joint_with_samples"] is not None
    assert [target["kind"] for target in document["targets"]] == ["termination_locus", "yield_locus", "bulk_density"]
    report = document["identifiability"]
    assert [entry["label"] for entry in report["targets"]] == ["termination locus (locus.csv)", "yield locus (yield.csv)", "bulk density (density.csv)"]
    assert len(report["profile"]) == 7 and all(math.isfinite(point["chi_squared"]) for point in report["profile"])
    assert report["verdict"].startswith("NOT CONVERGED") and not document["converged"]  # 3 iterations: the limit ended it
    assert ("POOR FIT" in report["verdict"]) == (document["loss"] > POOR_FIT_LOSS)  # these tiny cells fit poorly
    tester = document["tester"]
    assert tester["preshear_cells_Pa"] == [150.0, 300.5] and len(tester["responses"]) == 5
    assert [r["quantity"] for r in tester["responses"]] == ["preshear_shear", "yield_shear", "yield_shear", "bulk_density", "bulk_density"]
    assert document["forward_run"]["source"] == "config+tester" and document["forward_run_equivalents"] > 0.0
    history = (straight / "history.csv").read_text().splitlines()
    assert len(history) == 4 and "tester_values" in history[0] and "design" in history[0]
    first = dict(zip(history[0].split(","), history[1].split(",")))
    second = dict(zip(history[0].split(","), history[2].split(",")))
    for row in (first, second):  # each iteration records its own variances: a tester target's max(1, Σr²/(n − P))
        chi = [float(v) for v in row["target_chi_squared"].split(";")]
        points = [float(v) for v in row["target_points"].split(";")]
        variance = [float(v) for v in row["target_variances"].split(";")]
        for index in (1, 2):
            assert variance[index] == pytest.approx(max(1.0, chi[index] / (points[index] - 2)) if points[index] > 2 else 1.0, rel=1e-7)  # 9 digits in the CSV
    assert second["design"] == "True" and len(second["tester_values"].split(";")) == 5  # iteration 2 is the design's
    assert (straight / "calibration.png").stat().st_size > 10_000
    for key in ("adhesive_over_elastic", "friction_coefficient"):
        assert math.isfinite(document[key]["value"]) and document[key]["standard_error"] > 0.0

    assert _calibrate(cells, resumed, everything, "--iterations", "1") == 0
    assert _calibrate(cells, resumed, everything, "--iterations", "3", "--resume") == 0
    assert differing_datasets(straight / "calibration.checkpoint.h5", resumed / "calibration.checkpoint.h5") == []
    capsys.readouterr()


@pytest.mark.slow
@pytest.mark.xdist_group("calibration")
def test_a_testers_data_alone_calibrate_without_a_ring_cell_and_a_target_without_its_cell_is_refused(cells: dict[str, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "tester_only"
    assert _calibrate(cells, out, ("yield", "density"), ring=False) == 0
    document = json.loads((out / "result.json").read_text())
    assert document["forward_run"]["source"] == "tester" and "cell" not in document
    assert len(document["identifiability"]["targets"]) == 2
    assert "termination locus" in document["identifiability"]["verdict"] or document["identifiability"]["determined"]
    capsys.readouterr()
    assert _calibrate(cells, tmp_path / "a", ("yield",), tester=False) == 2
    assert "--tester-config" in capsys.readouterr().err
    assert _calibrate(cells, tmp_path / "b", ("locus",), ring=False) == 2
    assert "invalid --config" in capsys.readouterr().err
    assert _calibrate(cells, tmp_path / "c", ("locus", "locus")) == 2
    assert "at most one termination locus" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in "abc")
