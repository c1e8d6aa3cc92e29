"""Sensor noise as an evaluation perturbation, and the robustness sweep."""

import dataclasses
import json

import numpy as np
import pytest

from pointact.eval.robustness import RobustnessConfig, save_robustness_chart
from pointact.geometry.sensor import SensorNoiseConfig


@pytest.mark.sim
def test_metaworld_env_sensor_noise_is_seeded_per_episode():
    pytest.importorskip("metaworld")
    from pointact.envs.metaworld import MetaWorldEnv, MetaWorldEnvConfig

    noise = SensorNoiseConfig.level(1.0, extrinsic_cm=2.0, extrinsic_deg=2.0)
    cfg = MetaWorldEnvConfig(task="reach", cameras=("corner4",), image_size=64, sensor_noise=noise)
    assert MetaWorldEnvConfig(**dataclasses.asdict(cfg)).sensor_noise == noise  # how the harness copies it
    envs = [MetaWorldEnv(cfg), MetaWorldEnv(cfg), MetaWorldEnv(dataclasses.replace(cfg, sensor_noise=None))]
    try:
        a, b, clean = (e.reset(seed=5)[0] for e in envs)
        np.testing.assert_array_equal(a["depths"]["corner4"], b["depths"]["corner4"])
        np.testing.assert_array_equal(a["T_world_cam"]["corner4"], b["T_world_cam"]["corner4"])
        d, d0 = a["depths"]["corner4"], clean["depths"]["corner4"]
        both = (d > 0) & (d0 > 0)
        assert 0.001 < np.median(np.abs(d[both] - d0[both])) < 0.01  # millimetres of axial noise
        shift = np.linalg.norm(a["T_world_cam"]["corner4"][:3, 3] - clean["T_world_cam"]["corner4"][:3, 3])
        assert shift == pytest.approx(0.02, abs=1e-5)
        step, *_ = envs[0].step(np.zeros(4, np.float32))
        np.testing.assert_array_equal(step["T_world_cam"]["corner4"], a["T_world_cam"]["corner4"])  # fixed per episode
        assert not np.array_equal(step["depths"]["corner4"], d)  # new depth noise per frame
        other = envs[0].reset(seed=6)[0]
        assert not np.allclose(other["T_world_cam"]["corner4"], a["T_world_cam"]["corner4"])
    finally:
        for e in envs:
            e.close()


def test_robustness_config_and_chart(tmp_path):
    with pytest.raises(ValueError, match=">= 0"):
        RobustnessConfig(tasks=("reach",), noise_levels=(-1.0,))
    cfg = RobustnessConfig(tasks=("reach-v3",), noise_levels=(0, 1), extrinsic_errors=((0, 0), (2, 2)))
    assert cfg.tasks == ("reach",) and cfg.extrinsic_errors == ((0.0, 0.0), (2.0, 2.0))
    pt = {"rate": 0.5, "ci_low": 0.2, "ci_high": 0.8}
    curves = {"plain": {"noise": [{"level": 0.0, **pt}, {"level": 1.0, **pt}],
                        "extrinsic": [{"cm": 0.0, "deg": 0.0, **pt}, {"cm": 2.0, "deg": 2.0, **pt}]}}
    path = save_robustness_chart(curves, tmp_path / "r.png")
    assert path.stat().st_size > 10_000


def test_cli_parses_sweep_arguments():
    from pointact.cli.main import build_parser

    argv = ["bench", "robustness", "a", "b", "--levels", "0,1,2", "--extrinsic", "0:0,2:3", "--labels", "x,y"]
    args = build_parser(argv).parse_args(argv)
    assert args.checkpoints == ["a", "b"] and args.levels == [0.0, 1.0, 2.0]
    assert args.extrinsic == [(0.0, 0.0), (2.0, 3.0)]
    argv = ["eval", "ckpt", "--sensor-noise", "1.5", "--extrinsic-error", "2", "3"]
    args = build_parser(argv).parse_args(argv)
    assert args.sensor_noise == 1.5 and args.extrinsic_error == [2.0, 3.0]


@pytest.mark.slow
@pytest.mark.sim
def test_bench_robustness_end_to_end_on_a_tiny_checkpoint(tmp_path):
    pytest.importorskip("metaworld")
    from pointact.cli.main import main
    from pointact.envs.metaworld import MetaWorldEnvConfig
    from pointact.envs.metaworld.collect import collect_metaworld
    from pointact.train.experiments import get_config
    from pointact.train.trainer import train

    store = tmp_path / "episodes"
    collect_metaworld(["reach"], 1, store, workers=1, env=MetaWorldEnvConfig(image_size=64, cameras=("corner", "corner4")),
                      progress=False)  # the demo recipe's cloud cameras
    ckpt = train(get_config("metaworld_demo_sensor_noise", {
        "data.root": str(store), "output_dir": str(tmp_path / "run"), "vlm_cache_dir": "",
        "schedule.warmup_steps": "1", "global_batch_size": "4", "num_workers": "0", "log_every": "1",
        "ckpt_every": "2", "logger": "none", "steps": "2"})).last_checkpoint
    out = tmp_path / "bench"
    rc = main(["bench", "robustness", str(ckpt), "--tasks", "reach", "--eval-episodes", "1", "--eval-max-steps", "8",
               "--levels", "0,2", "--extrinsic", "0:0,3:3", "--out", str(out), "--no-progress"])
    assert rc == 0
    res = json.loads((out / "robustness.json").read_text())
    (curve,) = res["curves"].values()
    assert [p["level"] for p in curve["noise"]] == [0.0, 2.0] and len(curve["extrinsic"]) == 2
    assert (out / "robustness.png").is_file()
    noisy = json.loads(next(out.glob("*/noise2_ext0cm0deg/results.json")).read_text())
    assert noisy["env"]["sensor_noise"]["axial_sigma_m"] == pytest.approx(0.002)  # the rollouts saw the noise
    # run again with one more level: the three settings already evaluated are read back, only level 4 runs
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/*/results.json")}
    rc = main(["bench", "robustness", str(ckpt), "--tasks", "reach", "--eval-episodes", "1", "--eval-max-steps", "8",
               "--levels", "0,2,4", "--extrinsic", "0:0,3:3", "--out", str(out), "--no-progress"])
    assert rc == 0 and len(stamps) == 3  # (0, 0) is shared by both axes
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    again = json.loads((out / "robustness.json").read_text())["curves"]
    assert again[next(iter(again))]["noise"][:2] == curve["noise"]
    assert next(out.glob("*/noise4_ext0cm0deg/results.json")).is_file()
    rc = main(["bench", "robustness", str(ckpt), "--tasks", "reach", "--eval-episodes", "1", "--eval-max-steps", "8",
               "--levels", "0", "--extrinsic", "0:0", "--out", str(out), "--no-progress", "--force"])
    assert rc == 0
    clean = next(out.glob("*/noise0_ext0cm0deg/results.json"))
    assert clean.stat().st_mtime_ns != stamps[clean]  # --force evaluated it again


def test_sweep_reuses_only_results_of_the_same_setting_and_weights(tmp_path):
    import os

    from pointact.envs.metaworld import MetaWorldEnvConfig
    from pointact.eval.robustness import _reusable

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "model.safetensors").write_bytes(b"weights")
    cfg = RobustnessConfig(tasks=("reach", "push"), episodes_per_task=3)
    env = MetaWorldEnvConfig(sensor_noise=SensorNoiseConfig.level(1.0))
    path = tmp_path / "results.json"
    # written as the Meta-World runner writes it: the shared results writer's env / protocol / tasks blocks
    from pointact.eval.results import build_results
    from pointact.eval.rollout import EvalProtocol

    protocol = EvalProtocol(episodes_per_task=3, first_seed=cfg.seed)
    settings = {k: v for k, v in dataclasses.asdict(env).items() if k != "task"}
    episodes = [{"task": t, "seed": cfg.seed + k, "success": False, "steps": 1} for t in ("reach", "push") for k in range(3)]
    written = build_results(episodes, label="plain", protocol=protocol.to_dict(), env={"benchmark": "metaworld", **settings},
                            checkpoint=str(ckpt))
    path.write_text(json.dumps(written))
    assert _reusable(path, ckpt, env, cfg) is not None
    assert _reusable(path, ckpt, dataclasses.replace(env, sensor_noise=SensorNoiseConfig.level(2.0)), cfg) is None
    assert _reusable(path, ckpt, env, dataclasses.replace(cfg, episodes_per_task=4)) is None
    assert _reusable(path, ckpt, env, RobustnessConfig(tasks=("reach",), episodes_per_task=3)) is None
    assert _reusable(tmp_path / "missing.json", ckpt, env, cfg) is None
    later = path.stat().st_mtime + 10
    os.utime(ckpt / "model.safetensors", (later, later))  # retrained after the evaluation
    assert _reusable(path, ckpt, env, cfg) is None
