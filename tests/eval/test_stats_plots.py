"""Wilson intervals against reference values; chart and video files."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pointact.eval.stats import SuccessStats, wilson_interval


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [  # reference values (e.g. statsmodels proportion_confint(method="wilson"))
        (20, 20, 0.8389, 1.0),
        (10, 20, 0.2993, 0.7007),
        (0, 20, 0.0, 0.1611),
        (17, 20, 0.6396, 0.9476),
        (1, 3, 0.0615, 0.7923),
    ],
)
def test_wilson_matches_reference(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)


def test_wilson_properties():
    for n in (1, 5, 37):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
    # more trials, same rate -> narrower
    assert np.diff(wilson_interval(40, 80)) < np.diff(wilson_interval(10, 20))
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes <= trials"):
        wilson_interval(5, 3)
    s = SuccessStats.from_outcomes([True, False, True, True])
    assert (s.successes, s.trials) == (3, 4) and math.isclose(s.rate, 0.75)


def test_chart_and_gif_are_written(tmp_path):
    from pointact.eval.plots import save_success_chart, save_video

    res = {"a": {"push": {"rate": 0.5, "ci_low": 0.3, "ci_high": 0.7, "trials": 20}},
           "b": {"push": {"rate": 0.9, "ci_low": 0.7, "ci_high": 0.98, "trials": 20}}}
    png = save_success_chart(res, tmp_path / "c.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    frames = [np.full((16, 16, 3), i * 40, np.uint8) for i in range(5)]
    gif = save_video(frames, tmp_path / "v.gif")
    import imageio.v2 as imageio

    back = imageio.mimread(gif)
    assert len(back) == 5 and int(np.asarray(back[3])[..., :3].mean()) == 120
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        save_video(frames, tmp_path / "v.avi")
