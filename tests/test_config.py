"""The typed config loader: unknown keys (with the nearest suggested), wrong types, out-of-range values."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from jdem.scenarios.collision import CollisionConfig
from jdem.config import from_mapping, load_toml
from jdem.errors import ConfigError


def config_error(table: dict[str, Any]) -> ConfigError:
    with pytest.raises(ConfigError) as caught:
        from_mapping(CollisionConfig, table)
    return caught.value


def test_defaults_are_the_paper_parameters() -> None:
    config = from_mapping(CollisionConfig, {})
    assert config.relative_speed_m_per_s == 0.4
    assert config.radius_m == 1.1e-3
    contact = config.contact
    assert (contact.elastic_stiffness_N_per_m, contact.plastic_over_elastic, contact.adhesive_over_elastic) == (500.0, 0.2, 0.2)
    assert (contact.tangential_over_elastic, contact.friction_coefficient) == (0.04, 0.01)
    assert (contact.normal_viscosity_kg_per_s, contact.tangential_over_normal_viscosity, contact.plastic_depth_ratio) == (0.002, 0.25, 0.05)
    assert contact.coulomb_reference == "repulsive_part"


@pytest.mark.parametrize(
    ("table", "parameter", "suggestion"),
    [
        ({"relative_sped_m_per_s": 0.1}, "relative_sped_m_per_s", "relative_speed_m_per_s"),
        ({"contact": {"adhesive_over_elastc": 0.1}}, "contact.adhesive_over_elastc", "adhesive_over_elastic"),
        ({"particles": {"densty_kg_per_m3": 1000.0}}, "particles.densty_kg_per_m3", "density_kg_per_m3"),
    ],
)
def test_unknown_key_suggests_the_nearest(table: dict[str, Any], parameter: str, suggestion: str) -> None:
    error = config_error(table)
    assert error.parameter == parameter
    assert f"did you mean {suggestion!r}" in str(error)


def test_unknown_key_without_a_near_match_lists_the_known_keys() -> None:
    message = str(config_error({"zzz": 1}))
    assert "did you mean" not in message
    assert "relative_speed_m_per_s" in message and "impact_angle_deg" in message


@pytest.mark.parametrize(
    ("table", "parameter", "allowed"),
    [
        ({"radius_m": "big"}, "radius_m", "a number"),
        ({"radius_m": True}, "radius_m", "a number"),
        ({"partner": 3}, "partner", "a string"),
        ({"contact": 5}, "contact", "a table [contact]"),
        ({"contact": {"coulomb_reference": ["repulsive_part"]}}, "contact.coulomb_reference", "a string"),
    ],
)
def test_wrong_type_is_named(table: dict[str, Any], parameter: str, allowed: str) -> None:
    error = config_error(table)
    assert (error.parameter, error.allowed) == (parameter, allowed)


@pytest.mark.parametrize(
    ("table", "parameter", "allowed"),
    [
        ({"contact": {"plastic_over_elastic": 1.0}}, "contact.plastic_over_elastic", "> 0 and < 1"),  # k1 >= k2
        ({"contact": {"plastic_over_elastic": 0.0}}, "contact.plastic_over_elastic", "> 0 and < 1"),
        ({"contact": {"elastic_stiffness_N_per_m": -500.0}}, "contact.elastic_stiffness_N_per_m", "> 0"),
        ({"contact": {"adhesive_over_elastic": -0.1}}, "contact.adhesive_over_elastic", ">= 0"),
        ({"contact": {"plastic_depth_ratio": 1.0}}, "contact.plastic_depth_ratio", "> 0 and < 1"),
        ({"contact": {"coulomb_reference": "mercury"}}, "contact.coulomb_reference", "one of 'repulsive_part', 'absolute_normal'"),
        ({"relative_speed_m_per_s": 0.0}, "relative_speed_m_per_s", "> 0"),
        ({"impact_angle_deg": 90.0}, "impact_angle_deg", ">= 0 and < 90"),
        ({"partner": "floor"}, "partner", "one of 'sphere', 'wall'"),
        ({"radius_m": float("inf")}, "radius_m", "a finite number, > 0"),
    ],
)
def test_out_of_range_value_is_named_with_its_range(table: dict[str, Any], parameter: str, allowed: str) -> None:
    error = config_error(table)
    assert (error.parameter, error.allowed) == (parameter, allowed)
    assert parameter in str(error) and allowed in str(error)


def test_time_step_above_a_tenth_of_the_collision_time_is_an_error() -> None:
    collision_time = CollisionConfig().collision_time
    from_mapping(CollisionConfig, {"time_step_s": collision_time / 10.0})
    error = config_error({"time_step_s": 1.01 * collision_time / 10.0})
    assert error.parameter == "time_step_s"
    assert "t_c/10" in error.allowed


def test_over_damped_contact_is_an_error() -> None:
    assert config_error({"contact": {"normal_viscosity_kg_per_s": 1.0}}).parameter == "normal_viscosity_kg_per_s"


def test_integers_are_accepted_as_floats() -> None:
    config = from_mapping(CollisionConfig, {"relative_speed_m_per_s": 1, "contact": {"elastic_stiffness_N_per_m": 600}})
    assert isinstance(config.relative_speed_m_per_s, float) and config.relative_speed_m_per_s == 1.0
    assert isinstance(config.contact.elastic_stiffness_N_per_m, float)


def test_toml_syntax_errors_and_missing_files_are_config_errors(tmp_path: Path) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("relative_speed_m_per_s = = 1\n")
    with pytest.raises(ConfigError, match="valid TOML"):
        load_toml(broken)
    with pytest.raises(ConfigError, match="an existing TOML file"):
        load_toml(tmp_path / "missing.toml")


def test_a_toml_file_round_trips_into_a_config(tmp_path: Path) -> None:
    path = tmp_path / "collision.toml"
    path.write_text('relative_speed_m_per_s = 0.1\npartner = "wall"\n[contact]\nadhesive_over_elastic = 0.4\n')
    config = from_mapping(CollisionConfig, load_toml(path))
    assert (config.relative_speed_m_per_s, config.partner, config.contact.adhesive_over_elastic) == (0.1, "wall", 0.4)
