"""`jdem demo`: the main job end to end (on a cut-down cell here), and its refusals."""

from __future__ import annotations

import csv
import tomllib

import pytest

from jdem.cli import main
from jdem.runs.run_file import open_run

# 120 particles, 0.04 s of shear at f_o = 2 1/s: the whole pipeline in about a minute
SMALL = [
    "--set", "run.particle_count=120", "--set", "run.duration_s=0.04", "--set", "run.snapshot_interval_s=0.005",
    "--set", "filling.max_duration_s=0.06", "--set", "ring.rotation_frequency_per_s=2", "--min-strain-rate", "0",
    "--no-progress",
]


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out-dir", str(out), *SMALL]) == 0
    return out


def test_demo_writes_the_run_fields_locus_and_pictures(demo_dir):
    for name in ("demo.toml", "run.h5", "fields.h5", "locus.csv", "locus.png", "snapshot.png", "profile.csv", "profile.png"):
        assert (demo_dir / name).stat().st_size > 0, name
    config = tomllib.loads((demo_dir / "demo.toml").read_text())
    assert config["run"]["particle_count"] == 120 and config["contact"]["adhesive_over_elastic"] == 0.2
    with open_run(demo_dir / "run.h5") as run:
        assert run.time_s[-1] == pytest.approx(0.04, abs=1e-5)
        assert int((~run.fixed).sum()) == 120
    with (demo_dir / "locus.csv").open() as stream:
        rows = list(csv.DictReader(stream))
    assert rows and all(float(row["volume_fraction"]) > 0.0 for row in rows)


def test_demo_refuses_to_overwrite_without_force(demo_dir, capsys):
    before = (demo_dir / "locus.csv").read_bytes()
    assert main(["demo", "--out-dir", str(demo_dir), *SMALL]) == 2
    message = capsys.readouterr().err
    assert "--out-dir" in message and "run.h5" in message and "--force" in message
    assert (demo_dir / "locus.csv").read_bytes() == before


def test_demo_rejects_a_file_as_out_dir_and_resume_without_a_run(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    assert main(["demo", "--out-dir", str(target)]) == 2
    assert "--out-dir" in capsys.readouterr().err
    assert main(["demo", "--out-dir", str(tmp_path / "empty"), "--resume"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert not (tmp_path / "empty").exists()


def test_demo_validates_set_before_writing(tmp_path, capsys):
    assert main(["demo", "--out-dir", str(tmp_path / "d"), "--set", "ring.sector_angel_deg=30"]) == 2
    assert "sector_angle_deg" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
