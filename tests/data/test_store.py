"""Episode store: round trip, append, interruption, corruption errors, worker processes."""

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from pointact.data.store import EpisodeStore, EpisodeWriter, StoreError, StoreMetadata
from tests.data.conftest import make_actions, make_frame, write_store


def test_round_trip_exact(tiny_store):
    s = EpisodeStore(tiny_store)
    assert (s.num_episodes, s.num_frames) == (3, 15)
    np.testing.assert_array_equal(s.episode_starts, [0, 5, 8])
    np.testing.assert_array_equal(s.episode_index, [0] * 5 + [1] * 3 + [2] * 7)
    np.testing.assert_array_equal(s.frame_index[5:8], [0, 1, 2])
    assert s.instructions == ["task 0", "task 1", "task 2"] and s.tasks == ["t0", "t1", "t2"]
    np.testing.assert_array_equal(s.success, [True, False, True])
    np.testing.assert_array_equal(s.seeds, [10, 11, 12])
    md = s.metadata
    assert md.cameras == ["front", "wrist"] and md.has_depth == ["front", "wrist"]
    assert (md.state_dim, md.action_dim, md.fps, md.env) == (4, 3, 10, "synthetic")
    assert md.task_names == ["t0", "t1", "t2"]
    for g, (e, t) in [(0, (0, 0)), (6, (1, 1)), (14, (2, 6))]:
        f, ref = s.get_frame(g), make_frame(t, e)
        for cam in ("front", "wrist"):
            np.testing.assert_array_equal(f["images"][cam], ref["images"][cam])
            np.testing.assert_array_equal(f["depths"][cam], ref["depths"][cam])
            np.testing.assert_allclose(f["K_cam"][cam], ref["K_cam"][cam])
            np.testing.assert_allclose(f["T_world_cam"][cam], ref["T_world_cam"][cam])
        np.testing.assert_array_equal(f["state"], ref["state"])
        np.testing.assert_array_equal(f["action"], make_actions(t + 1, e)[t])
        assert f["instruction"] == f"task {e}" and (f["episode_index"], f["frame_index"]) == (e, t)
    ep = s.episode(2, images=True)
    np.testing.assert_array_equal(ep["action"], make_actions(7, 2))
    assert ep["images"]["front"].shape == (7, 24, 32, 3) and ep["success"] and ep["seed"] == 12
    summ = s.summary()
    assert summ["action_min"] == [0, 0, 100] and summ["action_max"] == [6, 2, 106]
    with pytest.raises(IndexError, match="15 frames"):
        s.get_frame(15)


def test_depth_in_millimetres_reads_back_in_metres(tmp_path):
    write_store(tmp_path / "mm.zarr", lengths=(2,), depth_unit="mm")
    s = EpisodeStore(tmp_path / "mm.zarr")
    raw = s.read("frames/depths/front", 0)
    assert raw.dtype == np.uint16
    ref = make_frame(0, 0)["depths"]["front"]
    np.testing.assert_allclose(s.get_frame(0)["depths"]["front"], ref, atol=5e-4)


def test_reopen_appends_and_checks_metadata(tiny_store):
    with EpisodeWriter(tiny_store) as w:
        assert w.num_episodes == 3
        w.add_episode([make_frame(t, 3) for t in range(2)], make_actions(2, 3), "task 3")
    s = EpisodeStore(tiny_store)
    assert (s.num_episodes, s.num_frames) == (4, 17)
    np.testing.assert_array_equal(s.get_frame(16)["state"], make_frame(1, 3)["state"])
    with pytest.raises(StoreError, match="action_dim"):
        EpisodeWriter(tiny_store, StoreMetadata(action_dim=7))


def test_error_mid_episode_keeps_finished_episodes_and_next_overwrites(tiny_store):
    bad = [make_frame(t, 3) for t in range(9)]
    bad[6]["state"] = np.zeros(5, np.float32)  # wrong shape after a flush (flush_every=4)
    with EpisodeWriter(tiny_store, flush_every=4) as w:
        with pytest.raises(ValueError, match=r"obs\['state'\] must be \(4,\)"):
            w.add_episode(bad, make_actions(9, 3), "broken")
        assert EpisodeStore(tiny_store).num_frames == 15  # uncommitted frames invisible
        w.add_episode([make_frame(t, 4) for t in range(2)], make_actions(2, 4), "after")
    s = EpisodeStore(tiny_store)
    assert s.num_episodes == 4 and s.instructions[-1] == "after"
    np.testing.assert_array_equal(s.get_frame(15)["state"], make_frame(0, 4)["state"])
    np.testing.assert_array_equal(s.get_frame(14)["images"]["front"], make_frame(6, 2)["images"]["front"])


def test_killed_writer_leaves_finished_episodes_readable(tmp_path):
    path = tmp_path / "killed.zarr"
    script = textwrap.dedent(f"""
        import os, signal, numpy as np
        from pointact.data.store import EpisodeWriter, StoreMetadata
        from tests.data.conftest import make_frame, make_actions
        w = EpisodeWriter({str(path)!r}, StoreMetadata(fps=10), flush_every=2)
        for e in range(2):
            w.add_episode([make_frame(t, e) for t in range(4)], make_actions(4, e), f"task {{e}}")
        w.begin_episode("never finished")
        for t in range(5):
            w.add_frame(make_frame(t, 9), make_actions(5, 9)[t])
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.run([sys.executable, "-c", script], env=env, timeout=120, capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    s = EpisodeStore(path)
    assert (s.num_episodes, s.num_frames) == (2, 8)
    assert s.read("frames/state").shape[0] > 8  # the unfinished frames are on disk, but not counted
    np.testing.assert_array_equal(s.get_frame(7)["images"]["wrist"], make_frame(3, 1)["images"]["wrist"])
    # A new writer removes the stale lock, truncates the tail and appends.
    with EpisodeWriter(path) as w:
        w.add_episode([make_frame(0, 5)], make_actions(1, 5), "resumed")
    s = EpisodeStore(path)
    assert s.num_frames == 9 and s.read("frames/state").shape[0] == 9
    assert s.instructions == ["task 0", "task 1", "resumed"]


KILL_DELAYS_MS = (0, 5, 10, 15, 20, 25, 30, 35, 40, 50, 60)


def test_new_store_killed_during_its_first_frame_can_be_reopened(tmp_path):
    """A writer SIGKILLed while it creates the arrays of a new store (its first frame) leaves a store
    that a new writer re-initialises and appends to; nothing committed is ever lost."""
    from tests.conftest import REPO_ROOT

    env = dict(os.environ, PYTHONPATH=f"{REPO_ROOT / 'src'}{os.pathsep}{REPO_ROOT}")
    for delay_ms in KILL_DELAYS_MS:
        path = tmp_path / f"killed-{delay_ms}.zarr"
        script = textwrap.dedent(f"""
            import sys
            from pointact.data.store import EpisodeWriter, StoreMetadata
            from tests.data.conftest import make_frame, make_actions
            w = EpisodeWriter({str(path)!r}, StoreMetadata(fps=10, env="synthetic"), flush_every=1)
            print("opened", flush=True)
            for e in range(1000):
                w.add_episode([make_frame(t, e) for t in range(2)], make_actions(2, e), f"task {{e}}")
        """)
        proc = subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            assert proc.stdout.readline() == b"opened\n", proc.stderr.read().decode()
            time.sleep(delay_ms / 1000)
            proc.send_signal(signal.SIGKILL)
            assert proc.wait(30) == -signal.SIGKILL
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            proc.stdout.close()
            proc.stderr.close()
        committed = EpisodeStore(path).num_episodes  # readable whatever the moment of the kill
        with EpisodeWriter(path) as w:  # before the fix: KeyError 'episodes' for a half-made store
            w.add_episode([make_frame(t, 7) for t in range(3)], make_actions(3, 7), "after the kill")
        s = EpisodeStore(path)
        assert s.num_episodes == committed + 1, delay_ms
        assert s.instructions == [f"task {e}" for e in range(committed)] + ["after the kill"]
        assert s.metadata.cameras == ["front", "wrist"] and s.metadata.env == "synthetic"
        np.testing.assert_array_equal(s.get_frame(s.num_frames - 1)["images"]["wrist"], make_frame(2, 7)["images"]["wrist"])


def test_arrays_half_made_by_a_killed_first_frame_are_replaced(tmp_path):
    """The moment the kill test above can only hit by chance (seen on a loaded machine): the writer
    died after creating some of the new store's arrays; the next writer replaces them."""
    from tests.conftest import REPO_ROOT

    path = tmp_path / "half.zarr"
    script = textwrap.dedent(f"""
        import os
        from pointact.data.store import EpisodeWriter, StoreMetadata
        w = EpisodeWriter({str(path)!r}, StoreMetadata(fps=10, env="synthetic"), flush_every=1)
        w._group.create_array("frames/state", shape=(0, 4), chunks=(64, 4), dtype="float32")
        w._group.create_array("frames/images/front", shape=(0, 2, 2, 3), chunks=(1, 2, 2, 3), dtype="uint8")
        # zarr writes an array's metadata and its implicit parent groups' concurrently: killed in
        # between, the array exists under a "frames" that is not a group
        os.remove(os.path.join({str(path)!r}, "frames", "zarr.json"))
        os._exit(0)  # gone without closing, like a SIGKILL here
    """)
    env = dict(os.environ, PYTHONPATH=f"{REPO_ROOT / 'src'}{os.pathsep}{REPO_ROOT}")
    subprocess.run([sys.executable, "-c", script], env=env, check=True, timeout=120)
    assert EpisodeStore(path).num_episodes == 0
    with EpisodeWriter(path) as w:
        w.add_episode([make_frame(t, 7) for t in range(3)], make_actions(3, 7), "after the kill")
    s = EpisodeStore(path)
    assert s.num_episodes == 1 and s.num_frames == 3 and s.instructions == ["after the kill"]
    np.testing.assert_array_equal(s.get_frame(2)["images"]["front"], make_frame(2, 7)["images"]["front"])


def test_writer_needs_a_zarr_with_atomic_writes():
    from pointact.data.store import _check_atomic_writes

    for ok in ("3.1.3", "3.1.6", "3.2.0rc1", "4.0"):
        _check_atomic_writes(ok)
    for old in ("3.0.10", "3.1.2", "2.18.7"):
        with pytest.raises(ImportError, match=r"zarr>=3\.1\.3"):
            _check_atomic_writes(old)


def test_second_live_writer_is_refused(tiny_store):
    with EpisodeWriter(tiny_store), pytest.raises(StoreError, match="one writer at a time"):
        EpisodeWriter(tiny_store)


def test_missing_and_corrupt_keys_name_key_and_file(tiny_store):
    s = EpisodeStore(tiny_store)
    (tiny_store / "frames" / "images" / "wrist" / "zarr.json").unlink()
    with pytest.raises(StoreError, match=r"'frames/images/wrist' is missing.*tiny.zarr/frames/images/wrist/zarr.json"):
        EpisodeStore(tiny_store).get_frame(0)
    chunk = tiny_store / "frames" / "images" / "front" / "c" / "3" / "0" / "0" / "0"
    chunk.write_bytes(b"not a zstd frame")
    with pytest.raises(StoreError, match=r"'frames/images/front' is corrupt.*tiny.zarr/frames/images/front"):
        s.get_frame(3)
    s.get_frame(2, images=False)  # other frames / keys still fine
    (tiny_store / "episodes" / "seed" / "zarr.json").unlink()
    with pytest.raises(StoreError, match=r"'episodes/seed' is missing"):
        EpisodeStore(tiny_store)
    with pytest.raises(StoreError, match="no episode store"):
        EpisodeStore(tiny_store / "nope")


@pytest.mark.parametrize("depth_unit", ["m", "mm"])
def test_frame_reads_from_chunk_files_equal_zarrs(tmp_path, depth_unit):
    """Images and depths are read from their chunk files (not through zarr's event loop): the same
    arrays as zarr's, writable and fresh; a chunk without a file and another codec go through zarr."""
    import zarr

    path = tmp_path / "s.zarr"
    write_store(path, lengths=(4, 3), depth_unit=depth_unit)
    s = EpisodeStore(path)
    ref = zarr.open_group(str(path), mode="r")
    frame_keys = [f"frames/{kind}/{cam}" for kind in ("images", "depths") for cam in ("front", "wrist")]
    for key in frame_keys:
        for i in range(s.num_frames):
            got, want = s.read(key, i), ref[key][i]
            assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_array_equal(got, want)
        assert s._frame_readers[key] is not None, f"{key} was read through zarr"
    assert s.read("frames/depths/front", 0).dtype == (np.uint16 if depth_unit == "mm" else np.float32)
    img = s.read("frames/images/front", 2)
    img[:] = 0  # a fresh writable array: the next read is unchanged
    np.testing.assert_array_equal(s.read("frames/images/front", 2), ref["frames/images/front"][2])
    s.read("frames/state", 1)
    assert s._frame_readers.get("frames/state") is None  # chunks of many frames: zarr reads them

    # a chunk without a file is zarr's fill value
    (path / "frames" / "images" / "wrist" / "c" / "5" / "0" / "0" / "0").unlink()
    fresh = EpisodeStore(path)
    np.testing.assert_array_equal(fresh.read("frames/images/wrist", 5), np.zeros((24, 32, 3), np.uint8))
    # another codec (uncompressed): zarr reads it
    data = ref["frames/images/front"][:]
    group = zarr.open_group(str(path), mode="a")
    arr = group.create_array("frames/images/front", shape=data.shape, chunks=(1, *data.shape[1:]),
                             dtype="uint8", compressors=None, overwrite=True)
    arr[:] = data
    other = EpisodeStore(path)
    np.testing.assert_array_equal(other.get_frame(4)["images"]["front"], data[4])
    assert other._frame_readers["frames/images/front"] is None


def _worker_read(args):
    store, i = args
    return int(store.get_frame(i)["episode_index"]), float(store.get_frame(i)["images"]["front"].mean())


def test_store_is_usable_from_worker_processes(tiny_store):
    s = EpisodeStore(tiny_store)
    s.get_frame(0)  # open handles in the parent first
    with mp.get_context("spawn").Pool(2) as pool:
        out = pool.map(_worker_read, [(s, i) for i in (0, 6, 14)])
    assert [e for e, _ in out] == [0, 1, 2]
    assert out[1][1] == pytest.approx(float(make_frame(1, 1)["images"]["front"].mean()))


def test_extras_round_trip_and_keyframe_key(tmp_path):
    from pointact.data import KeyframeDataset

    path = tmp_path / "extras.zarr"
    with EpisodeWriter(path, StoreMetadata(fps=5)) as w:
        for e, n in enumerate((4, 5)):
            extras = [{"pose": np.full(7, 10 * e + t, np.float32), "kf": np.bool_(t in (2, n - 1))} for t in range(n)]
            w.add_episode([make_frame(t, e, ("front",)) for t in range(n)], make_actions(n, e), "x", extras=extras)
        with pytest.raises(ValueError, match=r"extras must have keys \['kf', 'pose'\]"):
            w.add_episode([make_frame(0, 2, ("front",))], make_actions(1, 2), "x")
    s = EpisodeStore(path)
    assert s.extra_keys() == ["kf", "pose"]
    np.testing.assert_array_equal(s.get_frame(5)["pose"], np.full(7, 11))
    np.testing.assert_array_equal(s.episode(1)["kf"], [False, False, True, False, True])
    ds = KeyframeDataset(s, keyframe_key="kf", target="extra/pose")
    np.testing.assert_array_equal(ds.frames, [0, 2, 4, 6])
    np.testing.assert_array_equal(ds.target_frames, [2, 3, 6, 8])
    np.testing.assert_array_equal(ds[2]["action"], np.full((1, 7), 12))


def test_stored_infos_and_sources_are_what_a_resumed_run_skips(tmp_path):
    from pointact.data.store import stored_infos, stored_sources

    path = tmp_path / "infos.zarr"
    assert stored_infos(path) == [] and stored_sources(path) == set()  # no store yet
    with EpisodeWriter(path, StoreMetadata(fps=5)) as w:
        w.add_episode([make_frame(0, 0, ("front",))], make_actions(1, 0), "x", info={"source": "a/0", "k": 1})
        w.add_episode([make_frame(0, 1, ("front",))], make_actions(1, 1), "x")
    assert stored_infos(path) == [{"source": "a/0", "k": 1}, {}]
    assert stored_sources(path) == {"a/0", ""}
