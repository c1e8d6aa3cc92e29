"""``pointact demo`` stages reuse finished work (the markers read back from disk must match)."""

from __future__ import annotations

import pytest

pytest.importorskip("metaworld")

pytestmark = pytest.mark.sim


def test_collect_stage_reuses_a_matching_store_and_redoes_on_change(tmp_path):
    from pointact.data.store import EpisodeStore
    from pointact.eval.demo import stage_collect

    first = stage_collect(tmp_path, ["reach"], 1, workers=1, force=False, progress=False)
    zarr_json = tmp_path / "episodes" / "zarr.json"
    stamp = zarr_json.stat().st_mtime_ns
    again = stage_collect(tmp_path, ["reach"], 1, workers=1, force=False, progress=False)
    assert again == first and zarr_json.stat().st_mtime_ns == stamp, "a matching store must be reused"
    more = stage_collect(tmp_path, ["reach"], 2, workers=1, force=False, progress=False)
    assert more["episodes"] == 2 and EpisodeStore(tmp_path / "episodes").summary()["num_episodes"] == 2
