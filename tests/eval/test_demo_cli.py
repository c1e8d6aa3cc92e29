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


def test_demo_config_head_picks_its_defaults_and_round_trips():
    """``--head`` chooses the experiment / output directory unless given; the config serialises
    through config_io like the others; a wrong head says which exist."""
    import argparse

    from pointact.cli.demo import add_arguments
    from pointact.config_io import from_dict, to_dict
    from pointact.eval.demo import DemoConfig

    regression = DemoConfig()
    assert (str(regression.out_dir), regression.experiment_name) == ("outputs/demo", "metaworld_demo")
    keyframe = DemoConfig(head="classification", tasks=("push",))
    assert (str(keyframe.out_dir), keyframe.experiment_name) == ("outputs/demo_keyframe", "metaworld_demo_keyframe")
    assert DemoConfig(head="classification", out="x", experiment="e").experiment_name == "e"
    assert from_dict(DemoConfig, to_dict(keyframe)) == keyframe
    with pytest.raises(ValueError, match="must be one of"):
        DemoConfig(head="keyframe")
    assert keyframe.keyframe_rule == "sparsest"
    with pytest.raises(ValueError, match="keyframe_rule must be 'sparsest', 'motion' or 'pause'"):
        DemoConfig(head="classification", keyframe_rule="bends")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args([])
    assert (args.head, args.out, args.experiment) == ("regression", None, None)
