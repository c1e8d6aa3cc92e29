"""Training-seed statistics of ``pointact bench seeds``: per-task mean and spread, pooled Wilson interval."""

from __future__ import annotations

import pytest


def _result(rates: dict[str, tuple[int, int]]) -> dict:
    return {"tasks": {t: {"successes": k, "trials": n, "rate": k / n} for t, (k, n) in rates.items()}}


def test_mean_spread_and_pooled_interval_over_seeds():
    from pointact.eval.seeds import format_seeds_table, summarize_seeds
    from pointact.eval.stats import wilson_interval

    results = [_result({"pick-place": (9, 20), "push": (20, 20)}), _result({"pick-place": (5, 20), "push": (18, 20)}),
               _result({"pick-place": (13, 20), "push": (19, 20)})]
    s = summarize_seeds(results, [0, 1, 2])
    pp = s["tasks"]["pick-place"]
    assert pp["rates"] == [0.45, 0.25, 0.65] and pp["mean"] == pytest.approx(0.45)
    assert pp["sd"] == pytest.approx(0.2) and pp["sem"] == pytest.approx(0.2 / 3**0.5)
    assert (pp["pooled"]["successes"], pp["pooled"]["trials"]) == (27, 60)
    assert (pp["pooled"]["ci_low"], pp["pooled"]["ci_high"]) == pytest.approx(wilson_interval(27, 60))
    # the task mean per seed, then its spread over seeds
    assert s["mean"]["rates"] == pytest.approx([0.725, 0.575, 0.8])
    assert s["mean"]["pooled"]["trials"] == 120 and s["mean"]["pooled"]["successes"] == 84
    table = format_seeds_table(s)
    assert "pick-place" in table and "45 ± 20" in table and "45% [33,58] n=60" in table
    one = summarize_seeds(results[:1], [4])
    assert one["tasks"]["push"]["sd"] == 0.0 and one["seeds"] == [4]


def test_seeds_must_share_tasks_and_episodes():
    from pointact.eval.seeds import summarize_seeds

    with pytest.raises(ValueError, match="one result per seed"):
        summarize_seeds([_result({"push": (1, 2)})], [0, 1])
    with pytest.raises(ValueError, match="same tasks"):
        summarize_seeds([_result({"push": (1, 2)}), _result({"reach": (1, 2)})], [0, 1])
    with pytest.raises(ValueError, match="same episodes"):
        summarize_seeds([_result({"push": (1, 2)}), _result({"push": (1, 3)})], [0, 1])
