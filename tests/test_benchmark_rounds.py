"""`python -m benchmarks --rounds R`: each case's median over the rounds, the peers' medians, the cost's spread."""

from __future__ import annotations

import pytest

from benchmarks.__main__ import cost_spread, format_summary, peer_medians, rounds_summary


def _result(count: int, rate: float | None, round_index: int, cores: int | None = None) -> dict:
    result = {"model": "linear", "count": count, "precision": "float64", "contact_implementation": "native",
              "pinned_cores": cores, "round": round_index}
    return {**result, "error": "killed"} if rate is None else {**result, "particle_steps_per_s": rate}


def test_the_summary_is_the_median_of_the_rounds_that_measured_each_case() -> None:
    rounds = [
        [_result(1000, 1.0e6, 0), _result(8000, 4.0e6, 0), _result(8000, 3.0e6, 0, cores=1), _result(98000, None, 0)],
        [_result(1000, 2.0e6, 1), _result(8000, None, 1), _result(8000, 3.3e6, 1, cores=1), _result(98000, None, 1)],
        [_result(1000, 9.0e6, 2), _result(8000, 5.0e6, 2), _result(8000, 3.6e6, 2, cores=1), _result(98000, None, 2)],
    ]
    summary = rounds_summary(rounds)
    assert [(case["count"], case["pinned_cores"]) for case in summary] == [(1000, None), (8000, None), (8000, 1), (98000, None)]
    first, both, pinned, failed = summary
    assert first["rates"] == [1.0e6, 2.0e6, 9.0e6] and first["particle_steps_per_s"] == 2.0e6  # the median, not the mean
    assert first["us_per_particle_step"] == pytest.approx(0.5)
    assert both["rates"] == [4.0e6, 5.0e6] and both["particle_steps_per_s"] == 4.5e6  # the failed round left out
    assert pinned["particle_steps_per_s"] == 3.3e6
    assert failed["rates"] == [] and failed["particle_steps_per_s"] is None and failed["us_per_particle_step"] is None
    # not pinned: 0.5 µs at 1,000 against 1/4.5 µs at 8,000 (98,000 failed and does not count); pinned: one size only
    assert cost_spread(summary) == {("linear", "float64", "native", None): pytest.approx(4.5 / 2.0)}


def test_the_peers_medians_leave_out_failed_runs_and_the_table_gives_the_ratios_and_the_spread() -> None:
    peer_rounds = [
        {("linear", 1000): [{"peer": "liggghts -np 1", "particle_steps_per_s": 1.0e6}, {"peer": "liggghts -np 2", "error": "mpirun"}]},
        {("linear", 1000): [{"peer": "liggghts -np 1", "particle_steps_per_s": 3.0e6}, {"peer": "liggghts -np 2", "particle_steps_per_s": 2.0e6}]},
        {("linear", 1000): [{"peer": "liggghts -np 1", "particle_steps_per_s": 1.5e6}, {"peer": "liggghts -np 2", "particle_steps_per_s": 4.0e6}]},
    ]
    medians = peer_medians(peer_rounds)
    assert medians == {("linear", 1000): {"liggghts -np 1": 1.5e6, "liggghts -np 2": 3.0e6}}
    summary = rounds_summary([[_result(1000, 3.0e6, 0), _result(2000, 2.4e6, 0)]])
    table = format_summary(summary, medians, 3)
    assert "median over 3 rounds" in table
    assert "liggghts -np 1 1.5e+06 (ratio 2.00)" in table and "liggghts -np 2 3e+06 (ratio 1.00)" in table
    assert "dearest / cheapest = 1.25" in table
