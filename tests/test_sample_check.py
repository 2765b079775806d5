"""The between-sample error (`calibration.sample_check`): on a linear model whose samples differ by known parameter
offsets, the shifts are those offsets; the covariance is the shifts' sample covariance; the report's joint information
takes it in; and a parameter's standard error adds it in quadrature."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.identifiability import from_matrix, marginal_errors_z, report, with_sample_covariance
from calibration.loop import CalibrationEstimate, ParameterEstimate, with_sample_errors
from calibration.regression import ResponseHistory
from calibration.sample_check import SampleRows, check, sample_covariance, sample_shifts, steady_jacobian


def test_the_shifts_are_the_samples_parameter_offsets_on_a_linear_model() -> None:
    """r_s = J (z − z_s) on every row: the sample s is the model with its parameters moved by z_s; fitting it would move
    the estimate by z_s, so δz_s = z_s − mean z_s, whatever the rows' weights."""
    generator = np.random.default_rng(4)
    jacobian = generator.normal(size=(9, 2))
    offsets = np.array([[0.0, 0.0], [0.3, -0.1], [-0.2, 0.4]])
    residuals = -(offsets @ jacobian.T)  # at z = 0
    weight = generator.uniform(0.5, 3.0, size=9)
    shifts = sample_shifts(jacobian, weight, residuals, np.ones(9))
    np.testing.assert_allclose(shifts, offsets - offsets.mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(sample_shifts(jacobian, weight, residuals, np.full(9, 4.0)), 2.0 * shifts, atol=1e-12)  # f = 4: √f = 2
    centred = offsets - offsets.mean(axis=0)
    np.testing.assert_allclose(sample_covariance(shifts), centred.T @ centred / 2.0, atol=1e-12)
    with pytest.raises(ValueError, match="2 samples"):
        sample_covariance(shifts[:1])


def test_a_row_one_sample_did_not_see_counts_for_nothing_and_the_weights_follow_the_targets_variances() -> None:
    jacobian = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [5.0, -3.0]])
    offsets = np.array([[0.1, 0.2], [-0.1, 0.0]])
    residuals = -(offsets @ jacobian.T)
    residuals[1, 3] = 99.0  # a row sample 1 did not see (its count 0): left out, so the shifts stay the offsets'
    rows = [SampleRows(np.array([2.0, 2.0, 1.0, 1.0 if s == 0 else 0.0]), residuals[s], np.array([0, 0, 1, 1]), 10 * (s + 1)) for s in range(2)]
    outcome = check(("own", "other"), rows, jacobian, (1.0, 4.0), np.ones(4), 1.5)
    np.testing.assert_allclose(outcome.shifts_z, offsets - offsets.mean(axis=0), atol=1e-12)
    assert outcome.particle_steps == 30 and outcome.as_dict()["degrees_of_freedom"] == 1
    # the χ² of each sample: Σ n r²/σ_t² over the rows every sample saw
    expected = [2.0 * residuals[s, 0] ** 2 + 2.0 * residuals[s, 1] ** 2 + residuals[s, 2] ** 2 / 4.0 for s in range(2)]
    np.testing.assert_allclose(outcome.chi_squared, expected, rtol=1e-12)


def test_the_steady_jacobian_is_the_least_squares_slope_over_the_iterations() -> None:
    generator = np.random.default_rng(7)
    z = generator.normal(size=(8, 2))
    slope = np.array([[0.5, -1.0], [2.0, 0.3], [0.0, 1.0]])
    history = ResponseHistory(z, z @ slope.T + 1.5, np.ones((8, 3)))
    np.testing.assert_allclose(steady_jacobian(history), slope, atol=1e-7)


def test_the_covariance_widens_the_reports_joint_and_the_errors_add_in_quadrature() -> None:
    information = from_matrix("joint", np.array([[400.0, 30.0], [30.0, 25.0]]))
    covariance = np.array([[0.01, 0.002], [0.002, 0.04]])
    widened = with_sample_covariance(information, covariance)
    np.testing.assert_allclose(np.linalg.inv(widened.matrix), np.linalg.inv(information.matrix) + covariance, rtol=1e-10)
    singular = from_matrix("joint", np.array([[4.0, 0.0], [0.0, 0.0]]))  # a direction without information keeps none
    assert with_sample_covariance(singular, covariance).matrix[1, 1] == pytest.approx(0.0, abs=1e-12)
    document = report([information], ("kc", "mu"), 0.3, (), (), covariance)
    np.testing.assert_allclose(document["marginal_standard_error_z"], np.sqrt(np.diag(np.linalg.inv(information.matrix) + covariance)), rtol=1e-10)
    assert document["joint_with_samples"] is not None and report([information], ("kc", "mu"), 0.3)["joint_with_samples"] is None
    assert np.all(marginal_errors_z(widened) > marginal_errors_z(information))

    parameters = {"kc": ParameterEstimate(0.5, 0.04, 0.03, 0.04, 0.02), "mu": ParameterEstimate(0.3, 0.01, 0.01, 0.0, math.nan)}
    result = CalibrationEstimate(parameters, 0.0, 3, True, (information.matrix,), (1.0,), np.zeros(2))
    combined = with_sample_errors(result, {"kc": 0.03, "mu": 0.02})
    assert combined.parameters["kc"].standard_error == pytest.approx(0.05) and combined.parameters["kc"].sample_error == 0.03
    assert combined.parameters["mu"].standard_error == pytest.approx(math.hypot(0.01, 0.02))


def test_a_checkpoint_from_before_a_setting_resumes_as_its_default_and_not_as_another_value() -> None:
    """A calibration checkpoint written before a setting existed (here `tester_samples`) records no value for it: the
    older jdem ran as the default does, so it resumes with the default and is refused with another value."""
    from calibration.checkpoint import identity_differences
    from calibration.settings import CalibrationSettings
    import dataclasses as dc

    settings = dc.asdict(CalibrationSettings())
    older = {"start": {"mu": 0.3}, "settings": {key: value for key, value in settings.items() if key != "tester_samples"}}
    assert identity_differences(older, {"start": {"mu": 0.3}, "settings": settings}) == ""
    other = identity_differences(older, {"start": {"mu": 0.3}, "settings": {**settings, "tester_samples": 3}})
    assert "tester_samples" in other and "3" in other
    assert "start" in identity_differences(older, {"start": {"mu": 0.4}, "settings": settings})
