"""RLBench raw-demo reader, keyframes and importer on synthetic episodes in the exact on-disk format.

The episodes are pickled under the real class paths ``rlbench.demo.Demo`` and
``rlbench.backend.observation.Observation``: the test creates those modules in a temporary
directory, pickles with them, then removes them again, so the reader must cope without RLBench.
"""

from __future__ import annotations

import json
import pickle
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pointact.envs.rlbench import (
    DEPTH_SCALE,
    WORKSPACE_MAX_M,
    WORKSPACE_MIN_M,
    decode_depth_rgb,
    discover_keyframes,
    encode_depth_rgb,
    find_episodes,
    import_rlbench,
    load_episode,
    next_keyframe_index,
    pose_to_action,
    rlbench_camera_to_opencv,
)
from pointact.geometry.camera import backproject_depth, look_at, project_points

RES = 48
NEAR, FAR = 0.01, 4.5
TABLE_Z = 0.8
_OBS_FIELDS = [
    f"{cam}_{kind}" for cam in ("left_shoulder", "right_shoulder", "overhead", "wrist", "front")
    for kind in ("rgb", "depth", "mask", "point_cloud")
] + ["joint_velocities", "joint_positions", "joint_forces", "gripper_open", "gripper_pose", "gripper_matrix",
     "gripper_joint_positions", "gripper_touch_forces", "task_low_dim_state", "ignore_collisions", "misc"]


@pytest.fixture
def rlbench_modules(tmp_path, monkeypatch):
    """Fake ``rlbench.demo`` / ``rlbench.backend.observation`` importable only inside the fixture."""
    pkg = tmp_path / "fake_rlbench"
    (pkg / "rlbench" / "backend").mkdir(parents=True)
    (pkg / "rlbench" / "__init__.py").write_text("")
    (pkg / "rlbench" / "backend" / "__init__.py").write_text("")
    (pkg / "rlbench" / "demo.py").write_text(textwrap.dedent("""
        class Demo(object):
            def __init__(self, observations, random_seed=None, num_reset_attempts=None):
                self._observations = observations
                self.random_seed = random_seed
                self.num_reset_attempts = num_reset_attempts
    """))
    args = ", ".join(_OBS_FIELDS)
    body = "\n".join(f"        self.{f} = {f}" for f in _OBS_FIELDS)
    (pkg / "rlbench" / "backend" / "observation.py").write_text(
        f"class Observation(object):\n    def __init__(self, {args}):\n{body}\n")
    monkeypatch.syspath_prepend(str(pkg))
    import rlbench.backend.observation as obs_mod
    import rlbench.demo as demo_mod

    yield demo_mod.Demo, obs_mod.Observation
    for name in [m for m in sys.modules if m == "rlbench" or m.startswith("rlbench.")]:
        del sys.modules[name]


def rlbench_camera(eye, target):
    """An RLBench-convention camera: sensor pose E (sensor -> world; +z forward, +x image-left,
    +y image-up) and intrinsics with negative focal lengths, principal point at res / 2."""
    T_cv = look_at(np.asarray(eye), np.asarray(target)).astype(np.float64)
    E = T_cv @ np.diag([-1.0, -1.0, 1.0, 1.0])
    f = -RES / (2 * np.tan(np.deg2rad(60.0) / 2))
    K = np.array([[f, 0, RES / 2], [0, f, RES / 2], [0, 0, 1.0]])
    return E, K


def rlbench_pointcloud(depth_m, E, K):
    """RLBench's own back-projection (pointcloud_from_depth_and_camera_params), re-derived."""
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    pix = np.stack([u * depth_m, v * depth_m, depth_m], -1).reshape(-1, 3)
    R, C = E[:3, :3], E[:3, 3:4]
    P = np.concatenate([K @ np.concatenate([R.T, -R.T @ C], 1), [[0, 0, 0, 1]]], 0)
    world = np.linalg.inv(P) @ np.concatenate([pix, np.ones((len(pix), 1))], 1).T
    return world[:3].T.reshape(h, w, 3)


def plane_depth(E, K, z_plane):
    """Planar depth (along sensor z) of the horizontal plane z = z_plane, RLBench conventions."""
    u, v = np.meshgrid(np.arange(RES), np.arange(RES))
    rays_s = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # sensor frame, z = 1
    rays_w = E[:3, :3] @ rays_s
    t = (z_plane - E[2, 3]) / rays_w[2]
    return (t * rays_s[2]).reshape(RES, RES)


def encode_like_rlbench(depth_norm):
    """RLBench's float_array_to_rgb_image(depth, scale_factor=2**24 - 1), re-derived."""
    q = np.floor(depth_norm * DEPTH_SCALE + 0.5).astype(np.uint32)
    return np.stack([q // 65536, (q // 256) % 256, q % 256], -1).astype(np.uint8)


def crafted_trajectory(n=30):
    """Gripper closes at 10, the arm pauses over 18..22, ends at n - 1: keyframes [10, 18, n - 1]."""
    grip = np.ones(n)
    grip[10:] = 0.0
    vel = np.full((n, 7), 0.5)
    vel[18:23] = 0.0
    vel[-1] = 0.0
    return grip, vel


def write_episode(ep_dir: Path, Demo, Observation, E, K, seed: int, variation: int | None = None,
                  descriptions=("close the box",)):
    rng = np.random.default_rng(seed)
    grip, vel = crafted_trajectory()
    depth = plane_depth(E, K, TABLE_Z)
    for sub in ("front_rgb", "front_depth"):
        (ep_dir / sub).mkdir(parents=True)
    observations = []
    for i in range(len(grip)):
        rgb = rng.integers(0, 255, (RES, RES, 3), dtype=np.uint8)
        Image.fromarray(rgb).save(ep_dir / "front_rgb" / f"{i}.png")
        Image.fromarray(encode_like_rlbench((depth - NEAR) / (FAR - NEAR))).save(ep_dir / "front_depth" / f"{i}.png")
        fields = dict.fromkeys(_OBS_FIELDS)
        angle = 0.05 * i
        fields.update(
            joint_velocities=vel[i], joint_positions=np.zeros(7), gripper_open=float(grip[i]),
            gripper_pose=np.array([0.2 + 0.01 * i, 0.0, 1.0, 0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)]),
            ignore_collisions=np.array(float(i > 15)),
            misc={"front_camera_extrinsics": E, "front_camera_intrinsics": K,
                  "front_camera_near": NEAR, "front_camera_far": FAR},
        )
        observations.append(Observation(**fields))
    with (ep_dir / "low_dim_obs.pkl").open("wb") as f:
        pickle.dump(Demo(observations, random_seed=("MT19937", seed)), f)
    if variation is not None:  # all-variations layout keeps these in the episode folder
        with (ep_dir / "variation_number.pkl").open("wb") as f:
            pickle.dump(variation, f)
        with (ep_dir / "variation_descriptions.pkl").open("wb") as f:
            pickle.dump(list(descriptions), f)


@pytest.fixture
def dataset(tmp_path, rlbench_modules):
    Demo, Observation = rlbench_modules
    E, K = rlbench_camera(eye=(0.9, 0.1, 1.8), target=(0.2, 0.0, TABLE_Z))
    root = tmp_path / "rlbench"
    var0 = root / "close_box" / "variation0"
    write_episode(var0 / "episodes" / "episode0", Demo, Observation, E, K, seed=0)
    with (var0 / "variation_descriptions.pkl").open("wb") as f:
        pickle.dump(["close the box", "close the lid of the box"], f)
    write_episode(root / "close_box" / "all_variations" / "episodes" / "episode0", Demo, Observation, E, K,
                  seed=1, variation=2, descriptions=("shut the box",))
    return root, E, K


def test_pickle_carries_real_class_paths_and_reads_without_rlbench(dataset):
    root, _, _ = dataset
    raw = (root / "close_box" / "variation0" / "episodes" / "episode0" / "low_dim_obs.pkl").read_bytes()
    assert b"rlbench.backend.observation" in raw and b"rlbench.demo" in raw
    for name in [m for m in sys.modules if m == "rlbench" or m.startswith("rlbench.")]:
        del sys.modules[name]
    sys.path[:] = [p for p in sys.path if "fake_rlbench" not in p]
    eps = find_episodes(root, "close_box")
    assert [p.parent.parent.name for p in eps] == ["variation0", "all_variations"]
    a, b = (load_episode(p) for p in eps)
    assert len(a) == 30 and a.variation == 0 and a.instruction == "close the box"
    assert b.variation == 2 and b.descriptions == ["shut the box"]
    assert type(a.demo[3]).__module__ == "pointact.envs.rlbench.reader"
    assert a.demo[3].gripper_open == 1.0 and a.demo[12].gripper_open == 0.0


def test_restricted_unpickler_refuses_other_classes(tmp_path):
    bad = tmp_path / "low_dim_obs.pkl"
    bad.write_bytes(pickle.dumps(Path("/etc")))
    with pytest.raises(ValueError, match="refusing to unpickle"):
        load_episode(tmp_path, task="close_box")


def _global_pickle(module: str, name: str) -> bytes:
    """A protocol-2 pickle that only looks up ``module.name`` (GLOBAL opcode) and returns it."""
    return b"\x80\x02c" + module.encode() + b"\n" + name.encode() + b"\n."


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (_global_pickle("numpy.f2py.__main__", "ndarray"), r"refusing to unpickle numpy\.f2py\.__main__\.ndarray"),
        (_global_pickle("numpy.testing", "_reconstruct"), r"refusing to unpickle numpy\.testing\._reconstruct"),
        (_global_pickle("numpy", "load"), r"refusing to unpickle numpy\.load"),
        (pickle.dumps(np.zeros(3))[:20], r"cannot be read \((EOFError|UnpicklingError)"),
        # allowed callables with wrong arguments: TypeError etc. are wrapped too
        (b"\x80\x02cnumpy\ndtype\n)R.", r"cannot be read \(TypeError"),
    ],
    ids=["f2py-main", "other-numpy-module", "numpy-function", "truncated", "bad-arguments"],
)
def test_unpickler_allows_exact_pairs_only_and_names_the_file(tmp_path, payload, message):
    bad = tmp_path / "low_dim_obs.pkl"
    bad.write_bytes(payload)
    before = set(sys.modules)
    with pytest.raises(ValueError, match=message) as info:
        load_episode(tmp_path, task="close_box")
    assert str(bad) in str(info.value)
    assert not {m for m in set(sys.modules) - before if m.startswith("numpy.")}, "a numpy module was imported"


def test_numpy_arrays_and_scalars_of_numpy_1_and_2_pickles_load(tmp_path):
    from pointact.envs.rlbench.reader import load_pickle

    value = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.float64(2.5), "i": np.int64(-3)}
    variants = {f"protocol-{p}": pickle.dumps(value, protocol=p) for p in (3, 4, 5)}
    # numpy 1.x writes numpy.core.* (protocol 3 names globals as text lines, so they can be renamed)
    variants["numpy-1"] = variants["protocol-3"].replace(b"numpy._core.", b"numpy.core.")
    assert b"cnumpy.core.multiarray\n_reconstruct" in variants["numpy-1"]
    for name, raw in variants.items():
        path = tmp_path / f"{name}.pkl"
        path.write_bytes(raw)
        got = load_pickle(path)
        np.testing.assert_array_equal(got["a"], value["a"])
        assert got["s"] == 2.5 and got["i"] == -3 and got["a"].dtype == np.float32, name


def test_cli_import_refuses_a_hostile_pickle_instead_of_running_it(dataset, tmp_path):
    """Before the fix, a pickle naming numpy.f2py.__main__ ran f2py's main and `pointact import
    rlbench` exited 0 without writing a store."""
    import os
    import shutil
    import subprocess

    from tests.conftest import REPO_ROOT

    root, _, _ = dataset
    hostile = tmp_path / "hostile"
    shutil.copytree(root, hostile)
    pkl = hostile / "close_box" / "variation0" / "episodes" / "episode0" / "low_dim_obs.pkl"
    pkl.write_bytes(_global_pickle("numpy.f2py.__main__", "_reconstruct"))
    env = dict(os.environ, PYTHONPATH=f"{REPO_ROOT / 'src'}{os.pathsep}{REPO_ROOT}")
    proc = subprocess.run(
        [sys.executable, "-m", "pointact.cli.main", "import", "rlbench", str(hostile), "--out", str(tmp_path / "out"),
         "--tasks", "close_box", "--no-progress"],
        capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert f"{pkl}: refusing to unpickle numpy.f2py.__main__._reconstruct" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.strip().splitlines()[-1].startswith(
        "pointact import rlbench: "), proc.stderr  # one line, not a traceback
    assert "usage" not in (proc.stdout + proc.stderr).lower().replace("pointact", ""), proc.stdout  # f2py did not run


def test_depth_decodes_within_one_quantisation_step(dataset):
    root, E, K = dataset
    ep = load_episode(find_episodes(root, "close_box")[0])
    want = plane_depth(E, K, TABLE_Z)
    got = ep.depth("front", 5)
    step = (FAR - NEAR) / DEPTH_SCALE
    assert np.abs(got - want).max() <= step * 1.01 + 1e-6  # float32 rounding of metres included
    rng = np.random.default_rng(0)
    d = rng.uniform(NEAR, FAR, (16, 16))
    assert np.abs(decode_depth_rgb(encode_depth_rgb(d, NEAR, FAR), NEAR, FAR) - d).max() <= step + 1e-6
    # and our encoder equals RLBench's
    assert np.array_equal(encode_depth_rgb(d, NEAR, FAR), encode_like_rlbench((d - NEAR) / (FAR - NEAR)))


def test_point_clouds_land_where_the_camera_model_says(dataset):
    root, E, K = dataset
    ep = load_episode(find_episodes(root, "close_box")[0])
    obs = ep.frame(0, ("front",))
    K_cv, T_cv = obs["K_cam"]["front"], obs["T_world_cam"]["front"]
    assert K_cv[0, 0] > 0 and K_cv[1, 1] > 0
    xyz, _ = backproject_depth(obs["depths"]["front"], K_cv, T_cv)
    assert len(xyz) == RES * RES
    assert np.abs(xyz[:, 2] - TABLE_Z).max() < 2e-3  # every pixel on the table plane
    ref = rlbench_pointcloud(obs["depths"]["front"].astype(np.float64), E, K).reshape(-1, 3)
    assert np.abs(xyz - ref).max() < 1e-4  # identical to RLBench's own back-projection
    # world "up" is image "up", and the camera looks from E's position along E's z axis
    uv, z = project_points(np.array([[0.2, 0.0, TABLE_Z], [0.2, 0.0, TABLE_Z + 0.1]]), K_cv, T_cv)
    assert (z > 0).all() and uv[1, 1] < uv[0, 1]
    assert np.allclose(T_cv[:3, 3], E[:3, 3]) and np.allclose(T_cv[:3, 2], E[:3, 2], atol=1e-6)


def test_keyframes_on_a_crafted_trajectory():
    grip, vel = crafted_trajectory()
    assert discover_keyframes(grip, vel) == [10, 18, 29]
    long_pause = vel.copy()
    long_pause[18:26] = 0.0  # a pause longer than the debounce gives a second stop keyframe
    assert discover_keyframes(grip, long_pause) == [10, 18, 23, 29]
    late = grip.copy()
    late[28:] = 1.0  # gripper opens at 28, adjacent to the last frame: 28 is dropped
    assert discover_keyframes(late, vel) == [10, 18, 29]
    assert next_keyframe_index(30, [10, 18, 29]).tolist()[:12] == [10] * 10 + [18, 18]
    with pytest.raises(ValueError, match="velocities must be"):
        discover_keyframes(grip, vel[:5])


def test_camera_conversion_refuses_opencv_intrinsics():
    with pytest.raises(ValueError, match="negative focal"):
        rlbench_camera_to_opencv(np.eye(4), np.diag([100.0, 100.0, 1.0]))


def test_import_into_store_and_resume(dataset, tmp_path):
    from pointact.data.store import EpisodeStore

    root, _, _ = dataset
    dst = tmp_path / "store"
    counts = import_rlbench(root, dst, tasks=("close_box",), progress=False)
    assert counts == {"imported": 2, "skipped": 0, "frames": 6}  # decision points 0, 10, 18 per demo
    store = EpisodeStore(dst)
    assert store.num_episodes == 2 and store.metadata.action_dim == 7
    ep = store.episode(0)
    assert ep["info"]["keyframes"] == [10, 18, 29]
    assert ep["source_frame"][:, 0].tolist() == [0, 10, 18] and ep["target_frame"][:, 0].tolist() == [10, 18, 29]
    demo = load_episode(find_episodes(root, "close_box")[0]).demo
    # each decision point's action is the pose of the next keyframe
    np.testing.assert_allclose(ep["action"], np.stack([pose_to_action(demo[k]) for k in (10, 18, 29)]), atol=1e-6)
    assert np.isclose(ep["action"][2, 5], 0.05 * 29, atol=1e-5)  # yaw of the last keyframe
    assert ep["action"][0, 6] == 0.0 and ep["ignore_collisions"][:, 0].tolist() == [0.0, 1.0, 1.0]
    np.testing.assert_allclose(ep["state"][1, :3], demo[10].gripper_pose[:3], atol=1e-6)  # state of the frame
    frame = store.get_frame(1)
    xyz, _ = backproject_depth(frame["depths"]["front"], frame["K_cam"]["front"], frame["T_world_cam"]["front"])
    assert len(xyz) > 0 and (xyz >= np.array(WORKSPACE_MIN_M) - 1e-3).all() and (xyz <= np.array(WORKSPACE_MAX_M) + 1e-3).all()
    assert store.instructions == ["close the box", "shut the box"]
    again = import_rlbench(root, dst, tasks=("close_box",), progress=False)
    assert again == {"imported": 0, "skipped": 2, "frames": 0}
    assert EpisodeStore(dst).num_episodes == 2


def test_eval_client_needs_rlbench_and_converts_live_observations(dataset):
    root, E, K = dataset
    from pointact.eval import EvalProtocol, evaluate
    from pointact.eval.rlbench import RLBenchEvalConfig, rlbench_observation_to_raw

    for name in [m for m in sys.modules if m == "rlbench" or m.startswith("rlbench.")]:
        del sys.modules[name]
    sys.path[:] = [p for p in sys.path if "fake_rlbench" not in p]
    with pytest.raises(ImportError, match="CoppeliaSim"):
        evaluate("no-checkpoint", "rlbench", ["close_box"], EvalProtocol(episodes_per_task=1, parallel_envs=1))
    assert RLBenchEvalConfig().tasks[0] == "close_box" and len(RLBenchEvalConfig().tasks) == 10
    # a live observation: images and depth (metres) as attributes, cameras in misc
    demo = load_episode(find_episodes(root, "close_box")[0]).demo

    class Live:
        pass

    live = Live()
    live.__dict__.update(demo[0].__dict__)
    live.front_rgb = np.zeros((RES, RES, 3), np.uint8)
    live.front_depth = plane_depth(E, K, TABLE_Z).astype(np.float32)
    raw = rlbench_observation_to_raw(live, ["front"], "close the box")
    xyz, _ = backproject_depth(raw["depths"]["front"], raw["K_cam"]["front"], raw["T_world_cam"]["front"])
    assert np.abs(xyz[:, 2] - TABLE_Z).max() < 1e-4 and raw["state"].shape == (8,)
    # keyframe actions become planner poses [xyz, quat xyzw, open]
    from pointact.envs.rlbench import action_to_pose

    pose = action_to_pose(pose_to_action(demo[20]))
    np.testing.assert_allclose(pose[:7], demo[20].gripper_pose, atol=1e-6)
    assert pose[7] == 0.0


def test_cli_import_rlbench(dataset, tmp_path, capsys):
    from pointact.cli.main import main

    root, _, _ = dataset
    dst = tmp_path / "cli_store"
    assert main(["import", "rlbench", str(root), "--out", str(dst), "--tasks", "close_box", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["imported"] == 2 and out["frames"] == 6
    assert main(["import", "rlbench", str(root), "--out", str(dst), "--tasks", "close_box", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["skipped"] == 2
    # a task with no demonstrations: exit 1 and one line that names it, not a FileNotFoundError traceback
    assert main(["import", "rlbench", str(root), "--out", str(dst), "--tasks", "water_plants", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("pointact import rlbench: no RLBench episodes for task 'water_plants'"), err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
