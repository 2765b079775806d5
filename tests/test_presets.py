"""Every shipped config (experiments/*.toml, the packaged presets) is valid as it stands.

The experiments are the paper's runs and the reduced cells as users start them; a preset that no
longer parses, names a cell the geometry checks refuse, or points at a packing that is not in the
repository must fail here rather than hours into a user's run.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

import jdem
from jdem.scenarios import parse_config
from jdem.scenarios.ring_cell import make_cell

REPOSITORY = Path(__file__).resolve().parent.parent
CONFIGS = sorted((REPOSITORY / "experiments").glob("*.toml")) + sorted((Path(jdem.__file__).parent / "presets").glob("*.toml"))


def test_the_shipped_configs_are_found() -> None:
    names = {path.name for path in CONFIGS}
    assert {"ring_study.toml", "ring_calibration.toml", "ring_paper_full.toml", "demo.toml"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda path: path.name)
def test_a_shipped_config_parses_and_its_cell_and_packing_exist(path: Path) -> None:
    config = parse_config(tomllib.loads(path.read_text()))
    if config.scenario == "ring_cell":
        cell = make_cell(config)  # the geometry checks (sector wide enough, radii in order)
        assert cell.free_count == config.run.particle_count
        if config.filling.file is not None:
            assert (REPOSITORY / config.filling.file).is_file(), f"{path.name}: [filling] file {config.filling.file} is missing"
