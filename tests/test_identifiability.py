"""calibration.identifiability: the information of targets, its eigen decomposition, the profile's correction,
the verdict and the confidence regions, against hand-computed values (plain numpy, float64)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.identifiability import (
    CONFIDENCE_CHI_SQUARED,
    POOR_FIT_LOSS,
    PROFILE_STEPS,
    ProfilePoint,
    corrected_joint,
    describe_direction,
    from_matrix,
    information,
    joint,
    marginal_errors_z,
    parameter_errors,
    poor_fit,
    profile,
    profile_curvature_ratio,
    profile_lowest_steps,
    profile_ratio,
    region_boundary,
    report,
    with_profile,
)

FREE = ("kc", "mu")


def _rotation(angle: float) -> np.ndarray:
    return np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])


def test_information_is_the_weighted_normal_matrix_and_its_condition_number_the_singular_value_ratio() -> None:
    rng = np.random.default_rng(3)
    jacobian, count, variance = rng.normal(size=(6, 2)), rng.integers(1, 9, size=6).astype(float), 2.5
    part = information("locus", jacobian, count, variance)
    np.testing.assert_allclose(part.matrix, jacobian.T @ np.diag(count) @ jacobian / variance, rtol=1e-12)
    scaled = np.sqrt(count / variance)[:, None] * jacobian
    singular = np.linalg.svd(scaled, compute_uv=False)
    assert part.condition_number == pytest.approx(singular[0] / singular[1], rel=1e-10)
    assert part.best_error_z == pytest.approx(1.0 / singular[0], rel=1e-10)
    assert part.worst_error_z == pytest.approx(1.0 / singular[1], rel=1e-10)
    for column, value in zip(part.eigenvectors.T, part.eigenvalues):
        np.testing.assert_allclose(part.matrix @ column, value * column, atol=1e-10)
    with pytest.raises(ValueError, match="variance"):
        information("locus", jacobian, count, 0.0)


def test_a_valley_is_fixed_along_one_combination_and_the_joint_information_adds() -> None:
    # a target that sees only z0 + z1 (a valley along z0 − z1) and one that sees only z0
    valley = from_matrix("locus", 100.0 * np.outer([1.0, 1.0], [1.0, 1.0]) / 2.0)
    assert valley.eigenvalues[0] == pytest.approx(0.0, abs=1e-9) and math.isinf(valley.worst_error_z)
    np.testing.assert_allclose(valley.best_direction, np.array([1.0, 1.0]) / math.sqrt(2.0), atol=1e-12)
    np.testing.assert_allclose(np.abs(valley.worst_direction), np.array([1.0, 1.0]) / math.sqrt(2.0), atol=1e-12)
    assert describe_direction(FREE, valley.best_direction) == "0.707·log(kc/k2) +0.707·logit(mu)"
    density = from_matrix("density", np.diag([25.0, 0.0]))
    total = joint([valley, density])
    np.testing.assert_allclose(total.matrix, valley.matrix + density.matrix)
    np.testing.assert_allclose(marginal_errors_z(total), np.sqrt(np.diag(np.linalg.inv(total.matrix))), rtol=1e-12)
    assert np.all(np.isinf(marginal_errors_z(valley)))


def test_the_profile_curvature_scales_only_the_worst_direction_and_never_shrinks_the_errors() -> None:
    rotation = _rotation(0.4)
    total = from_matrix("joint", rotation @ np.diag([4.0, 400.0]) @ rotation.T)
    assert total.worst_error_z == pytest.approx(0.5)
    points = [ProfilePoint(s, 0.1, 0.2, 7.0 + 0.3 * s + 0.25 * s**2) for s in PROFILE_STEPS]
    assert profile_curvature_ratio(points) == pytest.approx(0.25, rel=1e-10)
    softer = with_profile(total, 0.25)
    assert softer.worst_error_z == pytest.approx(1.0, rel=1e-10)  # a quarter of the curvature: twice the error
    assert softer.best_error_z == pytest.approx(total.best_error_z, rel=1e-10)
    np.testing.assert_allclose(np.abs(softer.worst_direction), np.abs(total.worst_direction), atol=1e-10)
    assert with_profile(total, 3.0) is total and with_profile(total, math.nan) is total
    assert with_profile(total, -1.0).eigenvalues[0] == pytest.approx(0.0, abs=1e-9)  # a factor 0 leaves no information
    assert corrected_joint([total], points).worst_error_z == pytest.approx(1.0, rel=1e-10)
    assert math.isnan(profile_curvature_ratio(points[:2]))


def test_the_profile_evaluates_the_misfit_along_the_direction_at_its_standard_errors() -> None:
    seen: list[np.ndarray] = []

    def misfit(z: np.ndarray) -> float:
        seen.append(z.copy())
        return float(z[0] ** 2)

    centre, direction = np.array([math.log(0.2), 0.5]), np.array([0.6, 0.8])
    points = profile(centre, (0, 1), direction, 0.1, misfit, lambda z: (math.exp(z[0]), 1.0 / (1.0 + math.exp(-z[1]))))
    assert [point.steps for point in points] == list(PROFILE_STEPS)
    for point, z in zip(points, seen):
        np.testing.assert_allclose(z, centre + point.steps * 0.1 * direction, rtol=1e-12)
        assert point.kc_over_k2 == pytest.approx(math.exp(z[0])) and point.chi_squared == pytest.approx(z[0] ** 2)
    only_mu = profile(centre, (1,), np.array([1.0]), math.inf, misfit, lambda z: (math.exp(z[0]), 0.5))
    assert [z[1] - centre[1] for z in seen[-7:]] == pytest.approx(list(PROFILE_STEPS))  # no information: ±3 in z
    assert all(z[0] == centre[0] for z in seen[-7:]) and len(only_mu) == 7


def test_the_verdict_says_not_determined_with_the_combinations_where_a_parameter_is_not_fixed_to_10_percent() -> None:
    fixed = from_matrix("locus", np.diag([1.0 / 0.05**2, 1.0 / 0.05**2]))
    document = report([fixed], FREE, mu=0.2)
    assert document["determined"] and document["verdict"].startswith("determined")
    assert document["relative_standard_error"]["kc"] == pytest.approx(0.05)
    assert document["relative_standard_error"]["mu"] == pytest.approx(0.8 * 0.05)  # dμ/μ = (1 − μ) dz₁

    valley = from_matrix("termination locus", _rotation(math.pi / 4) @ np.diag([1.0 / 0.6**2, 1.0 / 0.02**2]) @ _rotation(math.pi / 4).T)
    tester = from_matrix("yield locus", np.diag([0.0, 4.0]))
    document = report([valley, tester], FREE, mu=0.2, missing_kinds=("bulk density",))
    assert not document["determined"] and set(document["undetermined_parameters"]) == {"kc", "mu"}
    verdict = document["verdict"]
    assert verdict.startswith("NOT DETERMINED") and "bulk density" in verdict
    assert document["targets"][0]["worst"]["combination"] == "0.707·log(kc/k2) +0.707·logit(mu)"
    assert document["targets"][0]["best"]["combination"] == "-0.707·log(kc/k2) +0.707·logit(mu)"
    total = joint([valley, tester])
    assert describe_direction(FREE, total.best_direction) in verdict and describe_direction(FREE, total.worst_direction) in verdict
    along = {part.label: part.along(total.worst_direction) for part in (valley, tester)}
    assert [entry["label"] for entry in document["information_along_worst"]] == sorted(along, key=along.get, reverse=True)
    assert f"comes from {max(along, key=along.get)}" in verdict
    assert [entry["label"] for entry in document["targets"]] == ["termination locus", "yield locus"]


def test_the_reported_errors_follow_a_flat_profile() -> None:
    total = from_matrix("locus", np.diag([1.0 / 0.05**2, 1.0 / 0.04**2]))
    soft = [ProfilePoint(s, 0.1, 0.2, 3.0 + 0.3 * s**2) for s in PROFILE_STEPS]  # curvature 30 % of Gauss–Newton's
    document = report([total], FREE, mu=0.2, profile_points=soft)
    assert document["profile_curvature_ratio"] == pytest.approx(0.3)
    assert document["determined"] and document["relative_standard_error"]["kc"] == pytest.approx(0.05 / math.sqrt(0.3))
    errors = parameter_errors(corrected_joint([total], soft), FREE, kc_over_k2=0.3, mu=0.2)
    assert errors["kc"] == pytest.approx(0.3 * 0.05 / math.sqrt(0.3), rel=1e-9) and errors["mu"] == pytest.approx(0.16 * 0.04, rel=1e-9)
    # a profile that does not rise within its reach of ±3 errors: the error is at least 3 times the curvature's, a bound
    flat = [ProfilePoint(s, 0.1, 0.2, 3.0 + 0.01 * s**2 + (0.3 if s == 1.0 else 0.0)) for s in PROFILE_STEPS]
    document = report([total], FREE, mu=0.2, profile_points=flat)
    assert document["profile_curvature_ratio"] == pytest.approx(1.0 / 9.0)
    assert not document["determined"] and document["undetermined_parameters"] == ["kc"]  # the worst direction is z0
    assert "at least 3 times the curvature's" in document["verdict"]
    errors = parameter_errors(corrected_joint([total], flat), FREE, kc_over_k2=0.3, mu=0.2)
    assert errors["kc"] == pytest.approx(0.3 * 0.05 * 3.0, rel=1e-9)


def test_the_confidence_region_is_the_chi_squared_contour_mapped_to_the_parameters() -> None:
    rotation = _rotation(0.3)
    part = from_matrix("joint", rotation @ np.diag([30.0, 900.0]) @ rotation.T)
    centre = np.array([math.log(0.3), math.log(0.2 / 0.8)])
    kc_over_k2, mu = region_boundary(centre, (0, 1), part)
    offsets = np.stack([np.log(kc_over_k2), np.log(mu / (1.0 - mu))], axis=1) - centre
    np.testing.assert_allclose(np.einsum("mi,ij,mj->m", offsets, part.matrix, offsets), CONFIDENCE_CHI_SQUARED, rtol=1e-9)
    one = from_matrix("locus", np.array([[100.0]]))
    kc_only, mu_fixed = region_boundary(centre, (0,), one)
    assert np.ptp(np.log(kc_only)) == pytest.approx(2.0 * math.sqrt(CONFIDENCE_CHI_SQUARED) / 10.0, rel=1e-6)
    np.testing.assert_allclose(mu_fixed, 0.2, rtol=1e-12)
    flat = from_matrix("valley", np.diag([0.0, 900.0]))
    kc_cut, _ = region_boundary(centre, (0, 1), flat, extent_z=2.0)
    assert np.log(kc_cut).max() - centre[0] == pytest.approx(2.0 * math.sqrt(CONFIDENCE_CHI_SQUARED), rel=1e-3)


def test_an_estimate_beside_the_misfits_minimum_widens_its_errors_to_reach_it_and_says_so() -> None:
    total = from_matrix("locus", np.diag([1.0 / 0.05**2, 1.0 / 0.04**2]))  # worst direction: z0, se 0.05
    falling = [ProfilePoint(s, 0.1, 0.2, 50.0 - 4.0 * s + 1.0 * s**2) for s in PROFILE_STEPS]  # c = 1, lowest at +2
    assert profile_lowest_steps(falling) == 2.0 and profile_ratio(falling) == pytest.approx(0.25)
    document = report([total], FREE, mu=0.2, profile_points=falling)
    assert document["profile_lowest_steps"] == 2.0
    assert document["relative_standard_error"]["kc"] == pytest.approx(0.10, rel=1e-9)  # 0.05 widened to 2 × 0.05
    assert "lowest +2 standard errors" in document["verdict"] and "not at the misfit's minimum" in document["verdict"]
    centred = [ProfilePoint(s, 0.1, 0.2, 50.0 + 0.3 * s + s**2) for s in PROFILE_STEPS]  # lowest at 0
    assert profile_lowest_steps(centred) == 0.0 and "minimum" not in report([total], FREE, mu=0.2, profile_points=centred)["verdict"]


def test_a_poor_fit_heads_the_verdict_and_a_fit_within_the_errors_does_not() -> None:
    """The (0.05, 0.05) recovery ended at a loss of 33 (μ → 1); the others at 0.03–3.5."""
    note = poor_fit(33.03)
    assert note.startswith("POOR FIT") and "33" in note and "5.7 errors" in note
    assert poor_fit(3.54) == "" and poor_fit(POOR_FIT_LOSS) == "" and poor_fit(math.nan) == ""
