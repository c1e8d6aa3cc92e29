"""Calibration check and refinement on a real LIBERO recording with known camera-pose errors.

LIBERO's protocol cameras are one fixed view (``agentview``) and the moving wrist camera, but
every LIBERO scene also defines the fixed ``frontview``, ``sideview`` and ``birdview`` cameras
(:data:`pointact.envs.libero.EXTRA_CAMERAS`): a recording with three fixed views, rendered by the
simulator and written to an episode store the way ``pointact import libero`` writes one
(workspace-cropped depth in millimetres), is what the check aligns.
"""

import numpy as np
import pytest

pytest.importorskip("libero.libero")
pytest.importorskip("scipy")

from pointact.geometry.calibration import (
    CalibrationConfig,
    CalibrationFrames,
    calibration_report,
    pose_difference,
)
from pointact.geometry.sensor import SensorNoiseConfig, random_pose_error

pytestmark = pytest.mark.sim
CAMERAS = ("agentview", "frontview", "sideview")
#: Refined-pose error accepted: measured on the four cases here (AMD EPYC) at most 1.26 mm / 0.073 deg
#: (agentview 0.29 mm / 0.005 and 0.29 / 0.012, sideview 1.26 / 0.073, frontview 0.24 / 0.006); the
#: criterion leaves ~1.3x of that.
MAX_REFINED_M, MAX_REFINED_DEG = 1.6e-3, 0.1
CFG = CalibrationConfig(iterations_per_stage=6)


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    from pointact.data.store import EpisodeStore, EpisodeWriter
    from pointact.envs.libero import LiberoEnv, LiberoEnvConfig
    from pointact.envs.libero.importer import libero_store_metadata

    env = LiberoEnv(LiberoEnvConfig(suite="spatial", task_id=0, cameras=CAMERAS, image_size=128, num_wait_steps=5))
    path = tmp_path_factory.mktemp("calib") / "libero.zarr"
    writer = EpisodeWriter(path, libero_store_metadata(CAMERAS, 128, recorded_by="test_calibration_libero"))
    try:
        obs, _ = env.reset(seed=0)  # LIBERO: the seed is the fixed init state number
        writer.begin_episode(env.instruction, task=env.task_name)
        for k in range(16):  # the hand moves down and sideways, then back up: the arm in different places
            action = np.array([0.5 * np.sin(k / 3), 0.6 * np.cos(k / 4), -0.4 if k < 8 else 0.4, 0, 0, 0, -1],
                              np.float32)
            writer.add_frame(obs, action)
            obs, *_ = env.step(action)
        writer.end_episode()
    finally:
        writer.close()
        env.close()
    return CalibrationFrames.from_store(EpisodeStore(path), frames=6)


def test_clean_recording_flags_nothing(frames):
    assert frames.cameras == sorted(CAMERAS) and len(frames.ee_world) == 6
    assert np.ptp(frames.ee_world, axis=0).max() > 0.03  # the end-effector moved between the frames
    report = calibration_report(frames, CFG)
    assert not any(r["flagged"] for r in report.values())
    for cam, r in report.items():
        assert r["ee_in_view"] == 1.0
        assert max(r["cross_view_m"].values()) < 0.001, (cam, r["cross_view_m"])  # sub-millimetre agreement


@pytest.mark.parametrize(("cam", "cm", "deg", "seed"), [
    ("agentview", 3, 3, 0),
    ("sideview", 5, 5, 3),
    pytest.param("agentview", 5, 2, 1, marks=pytest.mark.slow),
    pytest.param("frontview", 2, 5, 2, marks=pytest.mark.slow),
])
def test_perturbed_camera_is_flagged_and_recovered(frames, cam, cm, deg, seed):
    truth = np.asarray(frames.T_world_cam[cam], np.float64)
    error = random_pose_error(SensorNoiseConfig.level(0.0, extrinsic_cm=cm, extrinsic_deg=deg),
                              np.random.default_rng(seed))
    bad = frames.with_pose(cam, truth @ error)
    dt0, da0 = pose_difference(bad.T_world_cam[cam], truth)
    assert dt0 == pytest.approx(cm / 100, abs=1e-6) and da0 == pytest.approx(deg, abs=1e-3)
    report = calibration_report(bad, CFG)
    assert [c for c, r in report.items() if r["flagged"]] == [cam]
    dt, da = pose_difference(np.asarray(report[cam]["refined_T_world_cam"]), truth)
    assert dt < MAX_REFINED_M and da < MAX_REFINED_DEG, (dt, da)
