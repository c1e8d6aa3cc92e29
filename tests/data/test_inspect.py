"""`pointact inspect`: summary text and PNG renders of a tiny store."""

import numpy as np

from pointact.cli import inspect as inspect_cli
from pointact.cli.main import main


def test_inspect_prints_summary_and_renders_png(tiny_store, tmp_path, capsys):
    out = tmp_path / "png"
    rc = main(["inspect", str(tiny_store), "--out", str(out), "--frames", "2",
               "--workspace-min", "-0.5", "-0.5", "-0.01", "--workspace-max", "0.5", "0.5", "0.3"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "episodes 3   frames 15" in text and "front [24, 32] +depth" in text
    assert "action range: [+0, +6]  [+0, +2]  [+100, +106]" in text
    pngs = sorted(out.glob("*.png"))
    assert [p.name for p in pngs] == ["frame_000000.png", "frame_000014.png"]
    import matplotlib.image

    img = matplotlib.image.imread(pngs[0])
    assert img.shape[0] > 200 and img.shape[1] > 1000 and img[..., :3].std() > 0.05  # not blank


def test_inspect_json_and_missing_store(tmp_path, tiny_store, capsys):
    assert main(["inspect", str(tiny_store), "--json"]) == 0
    import json

    summary = json.loads(capsys.readouterr().out)
    assert summary["num_frames"] == 15 and np.isclose(summary["success_rate"], 2 / 3)
    assert main(["inspect", str(tmp_path / "missing")]) == 1

    # render_frame on its own: a frame's PNG shows that frame (two frames of the store render differently)
    import matplotlib.image

    from pointact.data.store import EpisodeStore
    from pointact.geometry import PointCloudConfig

    store = EpisodeStore(tiny_store)
    cloud = PointCloudConfig(cameras=tuple(store.metadata.cameras))
    first = matplotlib.image.imread(inspect_cli.render_frame(store, 0, tmp_path / "a.png", cloud))
    last = matplotlib.image.imread(inspect_cli.render_frame(store, 14, tmp_path / "b.png", cloud))
    assert first.shape == last.shape and first.shape[1] > 600 and first[..., :3].std() > 0.05
    # measured: 0.053 between frames 0 and 14; 0.0008 when both show frame 0 (only the titles differ)
    assert np.abs(first[..., :3] - last[..., :3]).mean() > 0.01
