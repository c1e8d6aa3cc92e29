"""``collect metaworld``, ``collect libero``'s usage and ``import lerobot`` through the real entry point, with their usage errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.cli.conftest import explain, run_cli


@pytest.mark.sim
def test_collect_metaworld_writes_a_store(tmp_path):
    pytest.importorskip("metaworld", reason="needs the sim extra: pip install 'pointact[sim]'")
    from pointact.data.store import EpisodeStore

    proc = run_cli("collect", "metaworld", "--tasks", "reach", "--episodes", "1", "--workers", "1",
                   "--image-size", "32", "--out", tmp_path / "store", "--no-progress")
    assert proc.returncode == 0, explain(proc)
    summary = json.loads(proc.stdout[proc.stdout.index("{"):])
    store = EpisodeStore(tmp_path / "store")
    assert summary["episodes"] == store.num_episodes == 1
    frame = store.get_frame(0)
    assert frame["images"]["corner4"].shape == (32, 32, 3) and np.isfinite(frame["state"]).all()


def test_collect_bad_usage_exits_2(tmp_path):
    proc = run_cli("collect", "metaworld", "--episodes", "1", "--out", tmp_path / "s")
    assert proc.returncode == 2 and "--tasks" in proc.stderr, explain(proc)
    proc = run_cli("collect", "isaac", "--tasks", "reach", "--episodes", "1", "--out", tmp_path / "s")
    assert proc.returncode == 2 and "invalid choice: 'isaac'" in proc.stderr, explain(proc)
    proc = run_cli("collect", "metaworld", "--tasks", "reach", "--episodes", "many", "--out", tmp_path / "s")
    assert proc.returncode == 2 and "invalid int value" in proc.stderr, explain(proc)
    proc = run_cli("collect", "libero", "--suite", "spatial", "--tasks", "bowl", "--episodes", "1", "--out",
                   tmp_path / "s")
    assert proc.returncode == 2 and "task indices" in proc.stderr, explain(proc)


def test_import_lerobot_writes_a_store(tmp_path):
    pytest.importorskip("pyarrow")
    pytest.importorskip("av")
    from pointact.data.store import EpisodeStore
    from tests.data.test_lerobot import LENGTHS, write_v21

    src = tmp_path / "lerobot"
    write_v21(src)
    proc = run_cli("import", "lerobot", src, "--out", tmp_path / "store.zarr")  # its depth camera has no parameters
    assert proc.returncode == 1 and "--camera-file" in proc.stderr, explain(proc)
    cams = tmp_path / "cams.json"
    K = [[40.0, 0.0, 16.0], [0.0, 40.0, 16.0], [0.0, 0.0, 1.0]]
    cams.write_text(json.dumps({"wrist": {"K_cam": K, "T_world_cam": np.eye(4).tolist()}}))
    proc = run_cli("import", "lerobot", src, "--out", tmp_path / "store.zarr", "--camera-file", cams)
    assert proc.returncode == 0, explain(proc)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["episodes"] == len(LENGTHS) and out["frames"] == sum(LENGTHS)
    store = EpisodeStore(tmp_path / "store.zarr")
    assert (store.num_episodes, store.num_frames) == (len(LENGTHS), sum(LENGTHS))
    proc = run_cli("import", "lerobot", src)
    assert proc.returncode == 2 and "--out" in proc.stderr, explain(proc)
    proc = run_cli("import", "kaggle", src, "--out", tmp_path / "x")
    assert proc.returncode == 2 and "invalid choice: 'kaggle'" in proc.stderr, explain(proc)
