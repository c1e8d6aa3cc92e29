"""Calibration check and refinement on a real Meta-World recording with known camera-pose errors."""

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")
pytest.importorskip("scipy")

from pointact.geometry import rotations as rot
from pointact.geometry.calibration import (
    CalibrationConfig,
    CalibrationFrames,
    calibration_report,
    ee_residuals,
    load_calibration,
    pose_difference,
)

pytestmark = pytest.mark.sim
CAMERAS = ("corner3", "corner4", "topview")


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    from pointact.envs.metaworld import MetaWorldEnv, MetaWorldEnvConfig
    from pointact.envs.metaworld.collect import record_expert_episode, write_episodes

    cfg = MetaWorldEnvConfig(task="pick-place", cameras=CAMERAS, image_size=128, max_episode_steps=60,
                             terminate_on_success=False)
    env = MetaWorldEnv(cfg)
    try:
        ep = record_expert_episode(env, seed=3)
    finally:
        env.close()
    path = tmp_path_factory.mktemp("calib") / "mw.zarr"
    write_episodes([ep], path, env_cfg=cfg)
    return path


@pytest.fixture(scope="module")
def frames(store_path):
    from pointact.data.store import EpisodeStore

    return CalibrationFrames.from_store(EpisodeStore(store_path), frames=6)


def _perturbed(T, cm, deg, seed):
    """``T @ E``: a camera-frame error of exactly ``cm`` centimetres and ``deg`` degrees."""
    rng = np.random.default_rng(seed)
    t, a = rng.normal(size=3), rng.normal(size=3)
    E = np.eye(4)
    E[:3, :3] = rot.axis_angle_to_matrix(np.deg2rad(deg) * a / np.linalg.norm(a))
    E[:3, 3] = cm / 100 * t / np.linalg.norm(t)
    return np.asarray(T, np.float64) @ E


#: Refined-pose error accepted: measured on the five cases here (AMD EPYC) at most 0.28 mm / 0.017 deg
#: (topview 0.20 mm / 0.017, corner4 0.04 / 0.005, corner3 0.28 / 0.013, two cameras 0.24 / 0.002,
#: the CLI 0.05 / 0.006); the criterion leaves ~1.5x of that.
MAX_REFINED_M, MAX_REFINED_DEG = 0.4e-3, 0.03
CFG = CalibrationConfig(iterations_per_stage=6)


def test_clean_recording_flags_nothing(frames):
    report = calibration_report(frames, CFG)
    assert not any(r["flagged"] for r in report.values())
    for cam, r in report.items():
        assert r["ee_in_view"] == 1.0
        assert max(r["cross_view_m"].values()) < 0.001, (cam, r["cross_view_m"])  # sub-millimetre agreement


@pytest.mark.parametrize(("cam", "cm", "deg", "seed"), [
    ("topview", 3, 3, 0),
    pytest.param("corner4", 5, 2, 1, marks=pytest.mark.slow),
    pytest.param("corner3", 2, 5, 2, marks=pytest.mark.slow),
])
def test_perturbed_camera_is_flagged_and_recovered(frames, cam, cm, deg, seed):
    truth = frames.T_world_cam[cam]
    bad = frames.with_pose(cam, _perturbed(truth, cm, deg, seed))
    dt0, da0 = pose_difference(bad.T_world_cam[cam], truth)
    assert dt0 > 0.015 and abs(da0 - deg) < 1e-3  # the camera centre moves by the translation and the rotation
    report = calibration_report(bad, CFG)
    assert [c for c, r in report.items() if r["flagged"]] == [cam]
    dt, da = pose_difference(np.asarray(report[cam]["refined_T_world_cam"]), truth)
    assert dt < MAX_REFINED_M and da < MAX_REFINED_DEG, (dt, da)
    # the end-effector moves away from its gripper points in the perturbed camera only
    near_bad = np.nanmedian(ee_residuals(bad, cam)["nearest_m"])
    near_ok = np.nanmedian(ee_residuals(frames, cam)["nearest_m"])
    assert near_bad != pytest.approx(near_ok, abs=1e-3)


@pytest.mark.slow
def test_two_disagreeing_cameras_need_a_reference(frames):
    two = CalibrationFrames({c: frames.depths[c] for c in ("corner4", "topview")},
                            {c: frames.K_cam[c] for c in ("corner4", "topview")},
                            {c: frames.T_world_cam[c] for c in ("corner4", "topview")}, frames.ee_world)
    truth = two.T_world_cam["topview"]
    bad = two.with_pose("topview", _perturbed(truth, 3, 3, 5))
    report = calibration_report(bad, CFG)
    assert not any(r["flagged"] for r in report.values())
    assert "--reference" in report["topview"]["verdict"] and report["topview"]["inconsistent_with"] == ["corner4"]
    report = calibration_report(bad, CFG, reference="corner4")
    assert report["topview"]["flagged"] and not report["corner4"]["flagged"]
    dt, da = pose_difference(np.asarray(report["topview"]["refined_T_world_cam"]), truth)
    assert dt < MAX_REFINED_M and da < MAX_REFINED_DEG


@pytest.mark.slow
def test_inspect_calib_cli_flags_writes_overlays_and_calibration(store_path, tmp_path):
    import shutil

    import zarr

    from pointact.cli.main import main

    bad = tmp_path / "bad.zarr"
    shutil.copytree(store_path, bad)
    arr = zarr.open_group(str(bad), mode="r+")["frames/T_world_cam/corner4"]
    truth = np.asarray(arr[0], np.float64)
    arr[:] = np.broadcast_to(_perturbed(truth, 4, 3, 7).astype(np.float32), arr.shape)
    out = tmp_path / "out"
    calib = tmp_path / "calib.json"
    rc = main(["inspect", str(bad), "--calib", "--calib-frames", "6", "--out", str(out),
               "--write-calibration", str(calib)])
    assert rc == 0
    for cam in CAMERAS:
        assert (out / f"calib_{cam}.png").stat().st_size > 10_000
    report = json.loads((out / "calib_report.json").read_text())
    assert [c for c, r in report.items() if r["flagged"]] == ["corner4"]
    poses = load_calibration(calib)
    dt, da = pose_difference(poses["corner4"]["T_world_cam"], truth)
    assert dt < MAX_REFINED_M and da < MAX_REFINED_DEG
