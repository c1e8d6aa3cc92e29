"""The one config serialisation (pointact.config_io): round trips, compatibility rules, old files, no torch."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest

from pointact.config_io import from_dict, to_dict
from pointact.data.config import DataConfig
from pointact.geometry.pointcloud import PointCloudConfig
from pointact.policy import EO1Config, Gr00tConfig, PointACTConfig, PolicyConfig, policy_config_from_dict
from pointact.policy.processor import ProcessorConfig
from pointact.ptv3.config import PTv3Config
from pointact.train.config import TrainConfig, config_fingerprint, diff_dicts
from pointact.train.experiments import get_config

from .conftest import FIXTURES_DIR, REPO_ROOT, TESTS_DIR

#: config.json, processor.json and train_config.json of the demo checkpoint trained before config_io
#: (train_config.json then carried a "_type" tag on every nested config, config.json nested sections untagged)
LEGACY = TESTS_DIR / "fixtures" / "legacy_demo_checkpoint"


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def test_every_policy_config_round_trips_through_json_text():
    for cfg in (PointACTConfig.tiny(), PointACTConfig.tiny(head="classification"), Gr00tConfig.tiny(),
                Gr00tConfig.tiny(use_points="multiscale"), EO1Config.tiny(use_points=True)):
        d = json.loads(json.dumps(to_dict(cfg)))
        assert d["policy_type"] == cfg.policy_type and "policy_type" not in d["ptv3" if d.get("ptv3") else "vlm"]
        back = from_dict(PolicyConfig, d)  # the base class: the tag picks the subclass
        assert type(back) is type(cfg) and back == cfg
        assert isinstance(back.point_cloud.workspace_min or (), tuple)


def test_train_config_round_trip_keeps_the_policy_subclass():
    cfg = get_config("libero_spatial_gr00t_point")
    d = json.loads(cfg.to_json())
    assert d["policy"]["policy_type"] == "gr00t" and '"_type"' not in json.dumps(d)
    back = from_dict(TrainConfig, d)
    assert back == cfg and type(back.policy).__name__ == "Gr00tConfig"
    assert back.data.layout == cfg.data.layout and isinstance(back.optim.betas, tuple)


def test_missing_keys_take_defaults_unknown_keys_warn_and_are_dropped(caplog):
    d = to_dict(PointACTConfig.tiny())
    del d["head_hidden"], d["ptv3"]["mlp_ratio"]  # written before these fields existed
    d["a_future_option"] = 3
    d["vlm"]["another_one"] = "x"
    with caplog.at_level(logging.WARNING, logger="pointact.config_io"):
        cfg = policy_config_from_dict(d)
    assert cfg.head_hidden == PointACTConfig.head_hidden and cfg.ptv3.mlp_ratio == PTv3Config.mlp_ratio
    text = caplog.text
    assert "PointACTConfig has no fields ['a_future_option']" in text and "vlm: VLMConfig has no fields ['another_one']" in text
    # keys a class declares as reference-code arguments are dropped without a word
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="pointact.config_io"):
        assert PTv3Config.from_dict({"in_channels": 9, "enable_flash": True, "traceable": True}).in_channels == 9
    assert caplog.text == ""


def test_bad_input_errors_say_what_is_wrong():
    with pytest.raises(ValueError, match=r"unknown policy_type 'pointacts'; did you mean 'pointact'"):
        policy_config_from_dict({"policy_type": "pointacts"})
    with pytest.raises(ValueError, match=r"needs its 'policy_type'"):
        policy_config_from_dict({"chunk_size": 4})
    with pytest.raises(ValueError, match=r"has policy_type 'gr00t' \(Gr00tConfig\), not a PointACTConfig"):
        PointACTConfig.from_dict(to_dict(Gr00tConfig.tiny()))
    with pytest.raises(ValueError, match=r"ProcessorConfig needs the fields \['policy_type'"):
        ProcessorConfig.from_dict({})
    with pytest.raises(ValueError, match="must be a JSON object"):
        from_dict(DataConfig, [1, 2])
    with pytest.raises(ValueError, match="n_action_steps"):  # the class's own validation
        policy_config_from_dict({**to_dict(PointACTConfig.tiny()), "n_action_steps": 99})


def test_configs_written_before_config_io_still_load():
    policy = policy_config_from_dict(_json(LEGACY / "config.json"))
    assert isinstance(policy, PointACTConfig) and policy.ptv3.enc_channels == (16, 32, 64)
    assert policy.point_cloud.features == "xyz_rgb_ee" and policy.point_cloud.workspace_min == (-0.55, 0.3, 0.01)
    processor = ProcessorConfig.from_dict(_json(LEGACY / "processor.json"))
    processor.check_policy(policy)  # the two files still agree field by field
    old_train = _json(LEGACY / "train_config.json")
    train = from_dict(TrainConfig, old_train)  # "_type" tags on every section
    assert train.policy == policy and train.data.layout.action[0].kind == "delta"
    # that recipe is today's metaworld_demo_topview: under the run's name and output_dir it resumes the checkpoint
    today = get_config("metaworld_demo_topview", ["--name=metaworld_demo", "--output_dir=outputs/demo/train"]).to_dict()
    assert diff_dicts(config_fingerprint(old_train), config_fingerprint(today)) == []
    lr_changed = get_config("metaworld_demo_topview", ["--name=metaworld_demo", "--optim.lr=0.5"]).to_dict()
    assert diff_dicts(config_fingerprint(old_train), config_fingerprint(lr_changed)) == ["optim.lr: 0.001 != 0.5"]


def test_the_ptv3_reference_fixture_config_loads():
    path = FIXTURES_DIR / "ptv3_reference" / "config.json"
    cfg = PTv3Config.from_dict(_json(path))
    assert cfg.enc_channels == (16, 32, 64, 128, 256) and PTv3Config.from_dict(cfg.to_dict()) == cfg


def test_optional_sections_stay_out_of_the_json_while_off():
    base = PointCloudConfig()
    assert "sensor_noise" not in base.to_dict() and "robot_mask" not in base.to_dict()


_TORCH_BLOCKED = r"""
import importlib.abc, json, sys

class NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "transformers", "safetensors", "accelerate"):
            raise ImportError(f"configuration code imported {name}")

sys.meta_path.insert(0, NoTorch())
from pathlib import Path
from pointact.config_io import from_dict, to_dict
from pointact.policy import EO1Config, Gr00tConfig, PointACTConfig, PolicyConfig, policy_config_from_dict
from pointact.policy.processor import ProcessorConfig
from pointact.data.config import DataConfig
from pointact.train.config import TrainConfig
from pointact.train.experiments import get_config, list_experiments
from pointact.train.overrides import apply_overrides

for exp in list_experiments():  # every named experiment builds and round-trips
    cfg = exp.factory()
    assert from_dict(TrainConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg, exp.name
cfg = apply_overrides(get_config("metaworld_demo"), ["--policy.ptv3.drop_path=0.1", "--data.seed=3"])
assert cfg.policy.ptv3.drop_path == 0.1 and cfg.data.seed == 3
for c in (PointACTConfig.tiny(), Gr00tConfig.tiny(use_points="last_stage"), EO1Config.tiny(use_points=True)):
    assert policy_config_from_dict(to_dict(c)) == c
legacy = Path(sys.argv[1])
policy_config_from_dict(json.loads((legacy / "config.json").read_text()))
ProcessorConfig.from_dict(json.loads((legacy / "processor.json").read_text()))
from_dict(TrainConfig, json.loads((legacy / "train_config.json").read_text()))
leaked = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "transformers"))
assert not leaked, leaked
print("configs ok without torch")
"""


def test_configuration_modules_import_and_work_without_torch():
    """Every configuration module imports, builds, overrides and (de)serialises with torch unimportable."""
    res = subprocess.run([sys.executable, "-c", _TORCH_BLOCKED, str(LEGACY)], capture_output=True, text=True,
                         cwd=REPO_ROOT, timeout=120, env={**__import__("os").environ, "PYTHONPATH": str(REPO_ROOT / "src")})
    assert res.returncode == 0, res.stderr[-3000:]
    assert "configs ok without torch" in res.stdout
