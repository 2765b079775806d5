"""`jdem contacts`: contact selection by contact point (also across the periodic seam), per-height means, plot, errors.

A synthetic ring run whose pairs are placed from the contact point each
should have (`contact_runs.pair_around`), r range 18.8–19.2 mm, heights 3 and
6 mm, dz = 2 mm:
- at 3 mm: a radial pair at φ = 30° (δ = 10 µm, f_n = 0.5 mN) and a pair
  across the seam φ = 0 with a tangential normal (δ = 30 µm, f_n = 1.5 mN; its
  contact point comes out at r ≈ 18.5 mm if j's periodic image is not used);
- at 6 mm: a vertical pair (δ = 20 µm, f_n = 0.8 mN);
- left out: a pair at r = 25 mm and one at z = 4.5 mm.
The first snapshot (t = 0) has every force and overlap doubled.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from contact_runs import contacts, cylindrical_point, pair_around, write_run
from ring_helpers import BOX_TABLE, RING_TABLE

from jdem.cli import EXIT_CONFIG_ERROR, main
from jdem.contact.history import NormalBranch
from jdem.scenarios import parse_config

RADIUS_M = 1.1e-3
RADIAL_RANGE = "0.0188:0.0192"
HEIGHTS = "3e-3,6e-3"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MAX_OVER_OVERLAP = 1.5  # every contact's δ_max is 1.5 δ
# (contact point (r, φ, z), normal in (r, φ, z), δ (m), f_n (N))
PAIRS = (
    ((19e-3, math.radians(30), 3.0e-3), (1.0, 0.0, 0.0), 10e-6, 0.5e-3),
    ((19e-3, 0.0, 3.5e-3), (0.0, 1.0, 0.0), 30e-6, 1.5e-3),
    ((19e-3, math.radians(20), 6.0e-3), (0.0, 0.0, 1.0), 20e-6, 0.8e-3),
    ((25e-3, math.radians(30), 3.0e-3), (1.0, 0.0, 0.0), 10e-6, 9e-3),
    ((19e-3, math.radians(45), 4.5e-3), (1.0, 0.0, 0.0), 10e-6, 9e-3),
)
BRANCHES = (NormalBranch.LOADING, NormalBranch.UNLOADING, NormalBranch.ADHESIVE, NormalBranch.LIMIT, NormalBranch.LIMIT)


def cartesian_normal(angle_rad: float, normal: tuple[float, float, float]) -> np.ndarray:
    radial, tangential, vertical = normal
    return np.array([radial * math.cos(angle_rad) - tangential * math.sin(angle_rad),
                     radial * math.sin(angle_rad) + tangential * math.cos(angle_rad), vertical])


def snapshot(time_s: float, scale: float):
    """Positions (2 K, 3), velocities and contacts (pair k is particles 2k, 2k + 1) with δ and f_n times `scale`."""
    centres = []
    for (r, phi, z), normal, overlap, _ in PAIRS:
        centres += pair_around(cylindrical_point(r, phi, z), cartesian_normal(phi, normal), scale * overlap, RADIUS_M)
    position = np.array(centres)
    touching = contacts([(2 * k, 2 * k + 1) for k in range(len(PAIRS))], [scale * p[2] for p in PAIRS], [scale * p[3] for p in PAIRS])
    touching = dataclasses.replace(touching, max_overlap_m=MAX_OVER_OVERLAP * touching.overlap_m, branch=np.array(BRANCHES, np.int8))
    return time_s, position, np.zeros_like(position), touching


@pytest.fixture(scope="module")
def ring_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    count = 2 * len(PAIRS)
    path = tmp_path_factory.mktemp("contacts") / "run.h5"
    return write_run(path, RING_TABLE, np.full(count, RADIUS_M), np.full(count, 1e-5), np.zeros(count, bool),
                     [snapshot(0.0, 2.0), snapshot(1.0, 1.0)])


def table_rows(printed: str) -> dict[float, list[str]]:
    """The per-height table: height (mm) -> [contacts, mean overlap (m), mean f_n (mN)]."""
    lines = printed.split("mean f_n (mN)\n")[1].split("history")[0].splitlines()
    return {float(line.split()[0]): line.split()[1:] for line in lines if not line.startswith("wrote")}


def test_contacts_are_selected_by_their_contact_point_and_averaged_per_height(ring_run: Path, tmp_path: Path, capsys) -> None:
    plot = tmp_path / "fig3.png"
    assert main(["contacts", str(ring_run), "--r", RADIAL_RANGE, "--z", HEIGHTS, "--plot", str(plot)]) == 0
    printed = capsys.readouterr().out
    assert "1 snapshot(s), t = 1 s (the run: 0 to 1 s (2 snapshots))" in printed
    assert "contact points at 18.8 <= r <= 19.2 mm within +-1 mm of each height" in printed
    rows = table_rows(printed)
    assert rows[3.0][0] == "2" and float(rows[3.0][1]) == pytest.approx(20e-6) and float(rows[3.0][2]) == pytest.approx(1.0)
    assert rows[6.0][0] == "1" and float(rows[6.0][1]) == pytest.approx(20e-6) and float(rows[6.0][2]) == pytest.approx(0.8)
    png = plot.read_bytes()
    assert png.startswith(PNG_SIGNATURE) and len(png) > 20_000


def test_the_history_per_height_gives_delta_max_the_overlap_over_first_loading_and_the_branch_shares(ring_run: Path, capsys) -> None:
    assert main(["contacts", str(ring_run), "--r", RADIAL_RANGE, "--z", HEIGHTS]) == 0
    printed = capsys.readouterr().out
    k1 = float(parse_config(RING_TABLE).contact.law().spring.plastic_stiffness_N_per_m)
    assert f"history (k1 = {k1:.4g} N/m)" in printed
    history = {float(line.split()[0]): line.split()[1:] for line in printed.split("adhesive (%)\n")[1].splitlines()}
    # 3 mm: pairs 0 (first loading) and 1 (un- and reloading), δ 10 and 30 µm, f_n 0.5 and 1.5 mN
    assert float(history[3.0][0]) == pytest.approx(MAX_OVER_OVERLAP * 20e-6)
    assert float(history[3.0][1]) == pytest.approx(20e-6 / (1.0e-3 / k1), rel=1e-3)
    assert history[3.0][2:] == ["50", "/", "50", "/", "0", "/", "0"]
    assert history[6.0][2:] == ["0", "/", "0", "/", "0", "/", "100"]  # pair 2: adhesive


def test_from_takes_every_snapshot_from_that_time(ring_run: Path, capsys) -> None:
    assert main(["contacts", str(ring_run), "--r", RADIAL_RANGE, "--z", HEIGHTS, "--from", "0"]) == 0
    printed = capsys.readouterr().out
    assert "2 snapshot(s), t = 0 to 1 s" in printed
    rows = table_rows(printed)
    assert rows[3.0][0] == "4" and float(rows[3.0][1]) == pytest.approx(30e-6) and float(rows[3.0][2]) == pytest.approx(1.5)
    assert rows[6.0][0] == "2" and float(rows[6.0][2]) == pytest.approx(1.2)


def test_a_height_without_contacts_is_reported_empty(ring_run: Path, capsys) -> None:
    assert main(["contacts", str(ring_run), "--r", RADIAL_RANGE, "--z", "3e-3,9e-3"]) == 0
    rows = table_rows(capsys.readouterr().out)
    assert rows[9.0] == ["0", "-", "-"] and rows[3.0][0] == "2"


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--r", "0.019", "--z", HEIGHTS], "invalid --r = '0.019': allowed a range R0:R1 in m"),
        (["--r", "0.02:0.01", "--z", HEIGHTS], "invalid --r = '0.02:0.01': allowed a range R0:R1 in m with 0 <= R0 < R1"),
        (["--r", "a:b", "--z", HEIGHTS], "invalid --r = 'a:b'"),
        (["--r", RADIAL_RANGE, "--z", "3e-3,x"], "invalid --z = '3e-3,x'"),
        (["--r", RADIAL_RANGE, "--z=-1e-3"], "invalid --z = '-1e-3': allowed heights >= 0"),
        (["--r", RADIAL_RANGE, "--z", HEIGHTS, "--dz", "4e-3"], "invalid --dz = 0.004: allowed at most the smallest spacing"),
        (["--r", RADIAL_RANGE, "--z", HEIGHTS, "--dz", "0"], "invalid --dz = 0.0"),
        (["--r", RADIAL_RANGE, "--z", HEIGHTS, "--from", "5"], "invalid --from = 5.0: allowed a time within the run, 0 to 1 s"),
        (["--r", "0.011:0.012", "--z", HEIGHTS], "no contacts with contact points at 11 <= r <= 12 mm"),
    ],
)
def test_bad_options_exit_2_naming_the_option_and_draw_nothing(ring_run: Path, tmp_path: Path, capsys, options, message) -> None:
    plot = tmp_path / "fig3.png"
    assert main(["contacts", str(ring_run), *options, "--plot", str(plot)]) == EXIT_CONFIG_ERROR
    error = capsys.readouterr().err
    assert error.startswith("jdem contacts: error: ") and message in error and error.count("\n") == 1
    assert not plot.exists()


def test_a_box_run_and_an_existing_plot_are_refused(ring_run: Path, tmp_path: Path, capsys) -> None:
    position = np.array([[0.003, 0.003, 0.003], [0.006, 0.006, 0.003]])
    box = write_run(tmp_path / "box.h5", BOX_TABLE, np.full(2, RADIUS_M), np.full(2, 1e-5), np.zeros(2, bool),
                    [(0.0, position, np.zeros((2, 3)), contacts([], [], []))])
    assert main(["contacts", str(box), "--r", RADIAL_RANGE, "--z", HEIGHTS]) == EXIT_CONFIG_ERROR
    assert "is a 'box' run, not a ring-cell run" in capsys.readouterr().err
    plot = tmp_path / "fig3.png"
    plot.write_bytes(b"keep me")
    assert main(["contacts", str(ring_run), "--r", RADIAL_RANGE, "--z", HEIGHTS, "--plot", str(plot)]) == EXIT_CONFIG_ERROR
    assert "invalid --plot" in capsys.readouterr().err and plot.read_bytes() == b"keep me"
