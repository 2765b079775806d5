"""`jdem collide`: one pair collision with Luding's contact law (paper Sect. 2.3, Fig. 2).

Two equal spheres (or a sphere and a flat wall) start touching (δ = 0) with
relative speed v_rel at an impact angle to the line of centres. The run is
configured through the same typed config as everything else
(`jdem.scenarios.collision.CollisionConfig`), so the allowed ranges and the error
messages are the config's; an error names the option, the config key and the
allowed range, and nothing is written.

Output:
- stdout: δ_max reached, coefficient of restitution (−v_n,out/v_n,in), contact
  duration and whether the pair separated;
- `--out` CSV (`jdem.runs.csv_files`), columns time_s, overlap_m, normal_force_N, tangential_force_N
  (|f_t|), branch (loading, unloading, limit, adhesive, no_contact): every
  step from the first one up to and including the first step after the
  particles separated (every simulated step if they did not separate);
- `--plot` PNG: force against overlap with the k1, k2 and −kc branch lines.

`--no-viscosity` sets γn = 0, and with it γt = (γt/γn) γn = 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from pathlib import Path
from typing import Any

from jdem.config import describe_range, from_mapping
from jdem.contact.law import ContactLaw
from jdem.errors import ConfigError
from jdem.runs.csv_files import write_collision_csv
from jdem.runs.paths import check_output_path
from jdem.scenarios.collision import CollisionConfig, CollisionSummary, simulate_collision, summarize


@dataclasses.dataclass(frozen=True)
class ConfigOption:
    """A command-line option that sets one config key.

    Attributes:
        flag: the option, e.g. ``--v-rel``.
        path: the key in `CollisionConfig`, e.g. ("contact", "adhesive_over_elastic").
        description: help text, with units.
    """

    flag: str
    path: tuple[str, ...]
    description: str

    @property
    def dest(self) -> str:
        return self.flag.removeprefix("--").replace("-", "_")

    @property
    def dotted_path(self) -> str:
        return ".".join(self.path)


OPTIONS: tuple[ConfigOption, ...] = (
    ConfigOption("--v-rel", ("relative_speed_m_per_s",), "relative speed v_rel (m/s)"),
    ConfigOption("--impact-angle", ("impact_angle_deg",), "angle between v_rel and the line of centres (deg), 0 = head-on"),
    ConfigOption("--partner", ("partner",), "the second body"),
    ConfigOption("--radius", ("radius_m",), "sphere radius a (m)"),
    ConfigOption("--dt", ("time_step_s",), "time step (s), 0 < dt <= t_c/10; default t_c/50"),
    ConfigOption("--duration", ("duration_collision_times",), "simulated time in collision times t_c"),
    ConfigOption("--k2", ("contact", "elastic_stiffness_N_per_m"), "maximal un/reloading stiffness k2 (N/m)"),
    ConfigOption("--k1-over-k2", ("contact", "plastic_over_elastic"), "plastic stiffness ratio k1/k2"),
    ConfigOption("--kc-over-k2", ("contact", "adhesive_over_elastic"), "adhesive stiffness ratio kc/k2"),
    ConfigOption("--phi-f", ("contact", "plastic_depth_ratio"), "plastic depth ratio φ_f (δ_f = φ_f d_eff)"),
    ConfigOption("--mu", ("contact", "friction_coefficient"), "sliding friction coefficient μ"),
    ConfigOption("--gamma-n", ("contact", "normal_viscosity_kg_per_s"), "normal viscosity γn (kg/s)"),
    ConfigOption("--coulomb-reference", ("contact", "coulomb_reference"), "what the Coulomb limit μ·f refers to"),
)
OPTION_BY_KEY = {option.path[-1]: option for option in OPTIONS}  # the config keys' last parts are unique


def config_field(path: tuple[str, ...]) -> tuple[dataclasses.Field, Any]:
    """The dataclass field of `CollisionConfig` at `path` and its resolved type annotation."""
    section: Any = CollisionConfig
    for name in path[:-1]:
        section = typing.get_type_hints(section)[name]
    fields = {field.name: field for field in dataclasses.fields(section)}
    return fields[path[-1]], typing.get_type_hints(section)[path[-1]]


def _help(option: ConfigOption) -> str:
    """The option's description with the config's default and allowed range (where the config states them)."""
    field, _ = config_field(option.path)
    notes = [] if field.default is None else [f"default {field.default}"]
    if any(field.metadata.get(key) is not None for key in ("low", "high", "choices")):
        notes.append(f"allowed {describe_range(field.metadata)}")
    return f"{option.description} ({'; '.join(notes)})" if notes else option.description


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `collide` subcommand to the `jdem` parser."""
    parser = subparsers.add_parser(
        "collide",
        help="simulate one pair collision and write its force-overlap record",
        description="Simulate one pair collision with Luding's contact law (paper Sect. 2.3, Fig. 2) "
        "and write its force-overlap record.",
    )
    viscosity = parser.add_mutually_exclusive_group()
    for option in OPTIONS:
        container = viscosity if option.path[-1] == "normal_viscosity_kg_per_s" else parser
        container.add_argument(option.flag, dest=option.dest, help=_help(option))
    viscosity.add_argument("--no-viscosity", action="store_true", help="no normal or tangential viscosity (γn = γt = 0)")
    parser.add_argument("--out", default="collision.csv", help="CSV file to write (default collision.csv)")
    parser.add_argument("--plot", metavar="PNG", help="also write the force-overlap diagram to this PNG file")
    parser.add_argument("--force", action="store_true", help="overwrite existing output files")
    parser.set_defaults(handler=run)


def config_mapping(args: argparse.Namespace) -> dict[str, Any]:
    """The config table of the options given on the command line (strings parsed as the config expects)."""
    table: dict[str, Any] = {}
    for option in OPTIONS:
        text = getattr(args, option.dest)
        if text is None:
            continue
        section = table
        for name in option.path[:-1]:
            section = section.setdefault(name, {})
        section[option.path[-1]] = _parse(option, text)
    if args.no_viscosity:
        table.setdefault("contact", {})["normal_viscosity_kg_per_s"] = 0.0
    return table


def _parse(option: ConfigOption, text: str) -> str | float:
    _, annotation = config_field(option.path)
    if annotation is str:
        return text
    try:
        return float(text)
    except ValueError:
        raise ConfigError(option.flag, text, "a number") from None


def build_config(args: argparse.Namespace) -> CollisionConfig:
    """Validated `CollisionConfig` from the options; a `ConfigError` names the option and the config key."""
    try:
        return from_mapping(CollisionConfig, config_mapping(args))
    except ConfigError as error:
        option = OPTION_BY_KEY.get(error.parameter.rsplit(".", 1)[-1])
        if option is None:
            raise
        message = f"invalid {option.flag} ({option.dotted_path}) = {error.value!r}: allowed {error.allowed}"
        raise ConfigError(option.flag, error.value, error.allowed, message) from None


def report(config: CollisionConfig, law: ContactLaw, summary: CollisionSummary) -> str:
    """The lines `jdem collide` prints."""
    contact = config.contact
    delta_f = float(law.spring.plastic_limit_overlap_m(config.effective_diameter_m))
    delta_star = float(law.spring.limit_max_overlap_m(config.effective_diameter_m))
    dt = config.resolved_time_step_s
    lines = [
        f"collision: sphere-{config.partner}, v_rel = {config.relative_speed_m_per_s:g} m/s, "
        f"impact angle = {config.impact_angle_deg:g} deg, radius = {config.radius_m:g} m",
        f"contact: k2 = {contact.elastic_stiffness_N_per_m:g} N/m, k1/k2 = {contact.plastic_over_elastic:g}, "
        f"kc/k2 = {contact.adhesive_over_elastic:g}, phi_f = {contact.plastic_depth_ratio:g}, "
        f"gamma_n = {contact.normal_viscosity_kg_per_s:g} kg/s, mu = {contact.friction_coefficient:g}",
        f"time step: dt = {dt:.4g} s = t_c/{config.collision_time / dt:.4g}, t_c = {config.collision_time:.4g} s, "
        f"{config.num_steps} steps",
        f"delta_max = {summary.max_overlap_m:.6g} m (delta_f = {delta_f:.6g} m, delta* = {delta_star:.6g} m)",
    ]
    if summary.separated:
        lines += [
            f"coefficient of restitution (normal) e = {summary.restitution:.6g}",
            f"contact duration = {summary.contact_duration_s:.6g} s",
            "separated: yes",
        ]
    else:
        lines += [
            "coefficient of restitution (normal) e = n/a",
            f"contact duration > {config.num_steps * dt:.6g} s",
            f"separated: no (still in contact after {config.duration_collision_times:g} t_c; "
            "the pair stuck, or try a longer --duration)",
        ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    config = build_config(args)
    out = Path(args.out)
    plot = None if args.plot is None else Path(args.plot)
    check_output_path("--out", out, args.force, ".csv")
    if plot is not None:
        check_output_path("--plot", plot, args.force, ".png")
    law = config.contact.law()
    _, record = simulate_collision(law, config)
    summary = summarize(config, record)
    rows = write_collision_csv(out, record)
    print(report(config, law, summary))
    print(f"wrote {out} ({rows} rows)")
    if plot is not None:
        # matplotlib is imported only when a plot is asked for: it costs every other run its start-up time
        from jdem.plots.force_overlap import ForceOverlapCurve, save_force_overlap_png

        label = rf"$v_{{rel}}$ = {config.relative_speed_m_per_s:g} m/s, $\gamma_n$ = {config.contact.normal_viscosity_kg_per_s:g} kg/s"
        save_force_overlap_png(plot, [ForceOverlapCurve.from_record(label, record)], law, config.effective_diameter_m)
        print(f"wrote {plot}")
    return 0
