"""The calibration's settings: which parameters, how long a window, how many per iteration, when to stop.

This module imports no JAX (the command line builds its options from it). The loop they drive
is `calibration.optimizer`.
"""

from __future__ import annotations

import dataclasses
import math

from jdem.errors import ConfigError

PARAMETERS = ("kc", "mu")  # z₀ = log kc/k2, z₁ = logit μ
FORWARD_PRECISIONS = ("float64", "float32")  # the locus cell's forward windows (the differentiated ones: float64)
TESTER_HISTORIES = ("fresh", "carried")  # calibration.tester_block's samples: a new one per iteration, or the last one
PARAMETER_KEYS = {"kc": "adhesive_over_elastic", "mu": "friction_coefficient"}  # the config's and result.json's names


@dataclasses.dataclass(frozen=True)
class CalibrationSettings:
    """How the calibration runs (module doc); validated on construction.

    Attributes:
        free_parameters: which of `PARAMETERS` are fitted ("kc": kc/k2, "mu": μ); the others stay at the start.
        window_steps: W, steps per window.
        steps_per_frame: k, steps between the frames averaged in a window (divides W).
        relaxation_windows: forward-only windows at the start of each iteration (>= 1: they also time
            the forward map for the cost accounting).
        measured_windows: windows with residuals and Jacobian per iteration (>= 1).
        forward_precision: the float type of the locus cell's forward windows (the relaxation windows, the
            profile's and the between-sample check's), "float64" or "float32"; the state goes into such a window
            as a float32 run carries it and comes out in float64. The differentiated windows are float64.
        max_iterations: the most iterations.
        damping: λ of the Levenberg–Marquardt step, relative to diag A (>= 0).
        max_step: the largest step, global norm in z (> 0).
        learning_rate: the factor on the (clipped) step (0 < · <= 1).
        tolerance: an iteration is quiet when every |δ_i| <= tolerance × se_i (> 0).
        patience: quiet iterations in a row that stop the loop, and iterations averaged (>= 1).
        pressure_scale_Pa: p_f of Eq. 5 for the windows' fits (reported, not fitted).
        jacobian_prior_weight: ρ (z², > 0), the weight of the measured windows' Jacobian against the
            iterations' responses in the regressed Jacobian (`calibration.optimizer.regressed_jacobian`):
            as much as one iteration √ρ away in z.
        selection_memory: m in [0, 1): the locus is selected (γ̇ ≥ γ̇_c) on the flow of the running sums
            S_k = m S_{k−1} + (iteration k's windows), an exponentially weighted average over about
            1/(1 − m) iterations (0: the iteration's own windows only).
        profile_windows: forward windows at each point of the misfit profile along the worst-fixed
            direction (`calibration.identifiability.profile`, 7 points after the loop; >= 1).
        sample_checks: other samples of the cells the parts run on at the estimate after the loop, for the
            between-sample error (`calibration.sample_check`: the ring cell's and the tester's fills of the next
            seeds; >= 0, 0: no check, 1 or more: the calibration's own sample and these).
        design_step: h (z, >= 0): iterations 2, …, P + 1 run at the start + h along one free parameter each
            (`calibration.loop`'s design; 0: none).
        tester_history: the tester samples' history, "fresh" (a new sample from the fill, consolidated and
            pre-sheared at each iteration's parameters, as a target's) or "carried" (the previous
            iteration's sample, pre-sheared `tester_relaxation_s` more) (`calibration.tester_block`).
        tester_samples: the fills a fresh tester sample is taken from in turn, one per iteration (the tester
            config's seed and the next ones; >= 1): the regression over the iterations then averages the
            fills' own offsets instead of fitting one fill's (`calibration.tester_block`).
        tester_relaxation_s: pre-shear of each carried tester sample per iteration before its differentiated
            window (s, > 0).
        tester_window_steps: the tester's differentiated window (steps, >= 1).
        stress_relative_error, density_relative_error: the stated relative errors of a tester target that
            states none (`calibration.tester_targets.with_relative_errors`; > 0).
    """

    free_parameters: tuple[str, ...] = PARAMETERS
    window_steps: int = 1000
    steps_per_frame: int = 50
    relaxation_windows: int = 40
    measured_windows: int = 1
    forward_precision: str = "float64"
    max_iterations: int = 15
    damping: float = 0.01
    max_step: float = 0.5
    learning_rate: float = 1.0
    tolerance: float = 1.0
    patience: int = 3
    pressure_scale_Pa: float = 200.0
    jacobian_prior_weight: float = 0.05
    selection_memory: float = 0.75
    profile_windows: int = 20
    sample_checks: int = 2
    design_step: float = 0.5
    tester_history: str = "fresh"
    tester_samples: int = 1
    tester_relaxation_s: float = 0.2
    tester_window_steps: int = 1000
    stress_relative_error: float = 0.1
    density_relative_error: float = 0.01

    def __post_init__(self) -> None:
        free = self.free_parameters
        if not free or len(set(free)) != len(free) or any(name not in PARAMETERS for name in free):
            raise ConfigError("params", ",".join(free), f"one or both of {', '.join(PARAMETERS)}, each once")
        integers = (
            ("window_steps", self.window_steps, 1), ("steps_per_frame", self.steps_per_frame, 1),
            ("relaxation_windows", self.relaxation_windows, 1), ("measured_windows", self.measured_windows, 1),
            ("max_iterations", self.max_iterations, 1), ("patience", self.patience, 1),
            ("profile_windows", self.profile_windows, 1), ("tester_window_steps", self.tester_window_steps, 1),
            ("tester_samples", self.tester_samples, 1), ("sample_checks", self.sample_checks, 0),
        )
        for name, value, least in integers:
            if not (isinstance(value, int) and value >= least):
                raise ConfigError(name, value, f"an integer >= {least}")
        if self.window_steps % self.steps_per_frame:
            raise ConfigError("steps_per_frame", self.steps_per_frame, f"a divisor of window_steps = {self.window_steps}")
        positive = (
            ("max_step", self.max_step), ("tolerance", self.tolerance), ("pressure_scale_Pa", self.pressure_scale_Pa),
            ("jacobian_prior_weight", self.jacobian_prior_weight), ("tester_relaxation_s", self.tester_relaxation_s),
            ("stress_relative_error", self.stress_relative_error), ("density_relative_error", self.density_relative_error),
        )
        for name, value in positive:
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(name, value, "a finite number > 0")
        if self.forward_precision not in FORWARD_PRECISIONS:
            raise ConfigError("forward_precision", self.forward_precision, " or ".join(FORWARD_PRECISIONS))
        if self.tester_history not in TESTER_HISTORIES:
            raise ConfigError("tester_history", self.tester_history, " or ".join(TESTER_HISTORIES))
        if self.tester_samples > 1 and self.tester_history != "fresh":
            raise ConfigError("tester_samples", self.tester_samples, "1 with the carried history (more only with fresh samples)")
        if not (math.isfinite(self.design_step) and self.design_step >= 0.0):
            raise ConfigError("design_step", self.design_step, "a finite number >= 0 (z)")
        if not (math.isfinite(self.damping) and self.damping >= 0.0):
            raise ConfigError("damping", self.damping, "a finite number >= 0")
        if not (math.isfinite(self.selection_memory) and 0.0 <= self.selection_memory < 1.0):
            raise ConfigError("selection_memory", self.selection_memory, "a number in [0, 1)")
        if not (math.isfinite(self.learning_rate) and 0.0 < self.learning_rate <= 1.0):
            raise ConfigError("learning_rate", self.learning_rate, "a number in (0, 1]")

    @property
    def free_index(self) -> tuple[int, ...]:
        """The positions in z of the free parameters."""
        return tuple(PARAMETERS.index(name) for name in self.free_parameters)
