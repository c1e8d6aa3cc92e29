"""Sharded evaluation: two ``pointact eval --shard`` processes, run at once, plus ``pointact eval --merge``
give the per-episode records of one unsharded process (Meta-World, a tiny saved checkpoint); the merge
refuses shards that do not belong together; ``--shard auto`` reads a SLURM array or torchrun."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from pointact.eval.shard import Shard, merge_shard_results, merge_shards, resolve_shard
from tests.cli.conftest import cli_argv, cli_env, explain, run_cli
from tests.conftest import REPO_ROOT

#: 2 tasks x 2 episodes, one env per wave: 4 waves, so each shard runs one episode of each task
EVAL = ["--env", "metaworld", "--tasks", "reach,push", "--episodes", "2", "--batch-envs", "1", "--max-steps", "3",
        "--videos", "1", "--no-progress"]  # fmt: skip
#: what a record must agree on between the sharded and the unsharded run
RECORD_KEYS = ("task", "seed", "success", "steps", "instruction", "chunks")


def _tiny_checkpoint(directory: Path) -> Path:
    """A tiny PointACT (random weights, tiny VLM at 28 px) saved as training saves it, rendering Meta-World at 64 px."""
    import torch

    from pointact.envs.metaworld import metaworld_point_cloud_config
    from pointact.policy import PointACTConfig, make_policy
    from pointact.vlm.config import VLMConfig
    from tests.serve.tiny_policy import save_checkpoint

    torch.manual_seed(0)
    cameras = ("corner4", "topview")
    cfg = PointACTConfig.tiny(state_dim=4, action_dim=4, chunk_size=4, n_action_steps=2,
                              point_cloud=metaworld_point_cloud_config(max_points=128, cameras=cameras),
                              vlm=VLMConfig(model_path="tiny", image_size=28, dtype="float32"))
    save_checkpoint(make_policy(cfg).eval(), directory, cameras=("corner4",))
    (directory / "metaworld_env.json").write_text(json.dumps({"image_size": 64, "cameras": list(cameras)}))
    return directory


@pytest.fixture(scope="module")
def sharded_run(tmp_path_factory):
    """One unsharded ``pointact eval`` and its two shards (one by ``--shard 0/2``, one by a SLURM array's
    variables with ``--shard auto``), the three processes at once."""
    pytest.importorskip("metaworld", reason="needs the sim extra: pip install 'pointact[sim]'")
    root = tmp_path_factory.mktemp("shard")
    ckpt = _tiny_checkpoint(root / "ckpt")
    slurm = {"SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "2", "SLURM_ARRAY_TASK_MIN": "0"}
    runs = {"whole": (["--out", root / "whole"], {}),
            "shard0": (["--out", root / "sharded", "--shard", "0/2"], {}),
            "shard1": (["--out", root / "sharded", "--shard", "auto"], slurm)}
    procs = {name: subprocess.Popen(cli_argv("eval", ckpt, *EVAL, *args), env={**cli_env(), **extra}, cwd=REPO_ROOT,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name, (args, extra) in runs.items()}
    done = {}
    try:
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=300)
            done[name] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for name, proc in done.items():
        assert proc.returncode == 0, f"{name}: {explain(proc)}"
    return root, done


def _records(results: dict) -> list[tuple]:
    return [tuple(e[k] for k in RECORD_KEYS) for e in results["episodes"]]


@pytest.mark.sim
def test_two_shard_processes_merge_into_the_records_of_one(sharded_run):
    root, procs = sharded_run
    whole = json.loads((root / "whole/results.json").read_text())
    parts = [json.loads((root / f"sharded/shard-{i}-of-2/results.json").read_text()) for i in range(2)]
    # each shard ran its waves, every 2nd from its index, with the seeds of the unsharded run
    seeds = {t: whole["tasks"][t]["seeds"] for t in ("reach", "push")}
    assert [(e["task"], e["seed"]) for e in parts[0]["episodes"]] == [("reach", seeds["reach"][0]),
                                                                      ("push", seeds["push"][0])]
    assert [(e["task"], e["seed"]) for e in parts[1]["episodes"]] == [("reach", seeds["reach"][1]),
                                                                      ("push", seeds["push"][1])]
    assert parts[1]["shard"]["index"] == 1 and parts[1]["shard"]["count"] == 2  # from the SLURM array variables
    assert parts[0]["shard"]["work_sha256"] == parts[1]["shard"]["work_sha256"]
    assert "pointact eval --merge" in procs["shard0"].stdout, explain(procs["shard0"])

    proc = run_cli("eval", "--merge", root / "sharded")
    assert proc.returncode == 0, explain(proc)
    merged = json.loads((root / "sharded/results.json").read_text())
    assert _records(merged) == _records(whole) and len(merged["episodes"]) == 4
    for key in ("tasks", "overall", "mean_success", "protocol", "label", "checkpoint", "first_seed"):
        if key == "tasks":
            strip = lambda tasks: {t: {k: v for k, v in b.items() if k != "videos"} for t, b in tasks.items()}  # noqa: E731
            assert strip(merged["tasks"]) == strip(whole["tasks"])
        else:
            assert merged[key] == whole[key], key
    assert merged["env"] == whole["env"] and merged["shards"]["count"] == 2
    assert (root / "sharded/success.png").is_file() and "merged 2 shards" in proc.stdout
    # the first episode of each task is recorded as in one process, by the shard that ran it
    assert [Path(v).name for t in ("reach", "push") for v in merged["tasks"][t]["videos"]] == [
        Path(v).name for t in ("reach", "push") for v in whole["tasks"][t]["videos"]]


@pytest.mark.sim
def test_the_merge_refuses_shards_that_do_not_belong_together(sharded_run, tmp_path, capsys):
    root, _ = sharded_run
    parts = [json.loads((root / f"sharded/shard-{i}-of-2/results.json").read_text()) for i in range(2)]
    whole = json.loads((root / "whole/results.json").read_text())

    def tampered(i: int, edit) -> list[dict]:
        copy = json.loads(json.dumps(parts))
        edit(copy[i])
        return copy

    with pytest.raises(ValueError, match=r"shards 1/2 are missing"):
        merge_shard_results(parts[:1])
    with pytest.raises(ValueError, match=r"shard 0/2 is given twice"):
        merge_shard_results([parts[0], parts[0], parts[1]])
    with pytest.raises(ValueError, match=r"evaluated another checkpoint"):
        merge_shard_results(tampered(1, lambda r: r["shard"].update(checkpoint_sha256="0" * 64)))
    with pytest.raises(ValueError, match=r"ran another protocol .*max_steps: 4 != 3"):
        merge_shard_results(tampered(1, lambda r: r["protocol"].update(max_steps=4)))
    with pytest.raises(ValueError, match=r"different work lists"):
        merge_shard_results(tampered(1, lambda r: r["shard"].update(work_sha256="f" * 64)))
    with pytest.raises(ValueError, match=r"a shard of 3"):
        merge_shard_results(tampered(1, lambda r: r["shard"].update(count=3)))
    with pytest.raises(ValueError, match=r"is in shard-1-of-2 twice or in two shards"):
        merge_shard_results(tampered(1, lambda r: r["episodes"].append(parts[0]["episodes"][0])))
    with pytest.raises(ValueError, match=r"holds other episodes than its part.*rerun it with --shard 1/2"):
        merge_shard_results(tampered(1, lambda r: r["episodes"].pop()))
    with pytest.raises(ValueError, match=r"not a shard's results"):
        merge_shard_results([whole])

    # on disk: an unfinished shard, shards of two splits, no shards at all; the CLI says so in one line
    out = tmp_path / "out"
    shutil.copytree(root / "sharded", out, ignore=shutil.ignore_patterns("results.json", "success.png"))
    (out / "shard-0-of-2" / "results.json").write_text(json.dumps(parts[0]))
    with pytest.raises(ValueError, match=r"shard-1-of-2 in .* have no results.json"):
        merge_shards(out)
    (out / "shard-1-of-2" / "results.json").write_text(json.dumps(parts[1]))
    (out / "shard-2-of-3").mkdir()
    with pytest.raises(ValueError, match=r"split \[2, 3\] ways"):
        merge_shards(out)
    (out / "shard-2-of-3").rmdir()
    assert _records(merge_shards(out)) == _records(whole)

    from pointact.cli.main import main

    capsys.readouterr()
    assert main(["eval", "--merge", str(tmp_path / "not_there")]) == 2
    assert "pointact eval --merge: " in (err := capsys.readouterr().err) and "is not a directory" in err
    (tmp_path / "no_shards").mkdir()
    assert main(["eval", "--merge", str(tmp_path / "no_shards")]) == 2
    assert "holds no shard directories" in capsys.readouterr().err
    assert main(["eval", str(tmp_path), "--merge", str(out)]) == 2  # a checkpoint and --merge: which one?


def test_shards_slice_the_work_list_and_come_from_the_launchers():
    units = list(range(7))
    assert [Shard(i, 3).select(units) for i in range(3)] == [[0, 3, 6], [1, 4], [2, 5]]
    assert sorted(u for i in range(3) for u in Shard(i, 3).select(units)) == units
    assert Shard.parse(" 2/5 ") == Shard(2, 5) and Shard(2, 5).dirname == "shard-2-of-5"
    for bad in ("2/2", "1", "-1/2", "a/b"):
        with pytest.raises(ValueError, match=r"I/N"):
            Shard.parse(bad)
    # SLURM arrays (--array=0-3, or 1-4), torchrun / accelerate launch; nothing set: the whole work list
    assert resolve_shard("auto", {"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "4"}) == Shard(3, 4)
    assert resolve_shard("auto", {"SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "4",
                                  "SLURM_ARRAY_TASK_MIN": "1"}) == Shard(0, 4)
    # not asked to shard: the launcher's variables are not read
    assert resolve_shard(None, {"SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "4"}) is None
    assert resolve_shard("auto", {"RANK": "1", "WORLD_SIZE": "2"}) == Shard(1, 2)
    assert resolve_shard(None, {}) is None
    assert resolve_shard("0/1", {"RANK": "1", "WORLD_SIZE": "2"}) == Shard(0, 1)  # explicit wins
    with pytest.raises(ValueError, match=r"none is set; pass --shard I/N"):
        resolve_shard("auto", {})
    with pytest.raises(ValueError, match=r"--array=0-N-1"):
        resolve_shard("auto", {"SLURM_ARRAY_TASK_ID": "7", "SLURM_ARRAY_TASK_COUNT": "4"})


@pytest.mark.slow
@pytest.mark.sim
def test_the_slurm_array_example_shards_libero_and_merges_into_one_run(tmp_path):
    """``examples/slurm/eval_libero_array.sbatch`` run by bash as two array tasks (no SLURM here: the
    variables a SLURM array sets), at a toy size; their merge holds the records of one unsharded run."""
    pytest.importorskip("libero.libero", reason="needs LIBERO: pip install -e '.[libero]'")
    import os
    import sys

    import torch

    from pointact.envs.libero import libero_point_cloud_config
    from pointact.policy import PointACTConfig, make_policy
    from pointact.vlm.config import VLMConfig
    from tests.serve.tiny_policy import save_checkpoint

    torch.manual_seed(0)
    cfg = PointACTConfig.tiny(state_dim=8, action_dim=7, chunk_size=16, n_action_steps=8,
                              point_cloud=libero_point_cloud_config(max_points=256, cameras=("agentview",)),
                              vlm=VLMConfig(model_path="tiny", image_size=28, dtype="float32"))
    ckpt = save_checkpoint(make_policy(cfg).eval(), tmp_path / "ckpt")
    toy = ["--tasks", "spatial:0,spatial:1", "--episodes", "2", "--max-steps", "9", "--videos", "0"]
    script = REPO_ROOT / "examples/slurm/eval_libero_array.sbatch"
    env = {**cli_env(), "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}", "SUITES": "spatial",
           "SHARDS": "2", "DEVICE": "cpu", "EVAL_ARGS": " ".join(toy)}
    procs = [subprocess.Popen(["bash", str(script), str(tmp_path / "out"), str(ckpt)], cwd=REPO_ROOT,
                              env={**env, "SLURM_ARRAY_TASK_ID": str(i), "SLURM_ARRAY_TASK_COUNT": "2"},
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    whole = run_cli("eval", ckpt, "--env", "libero", *toy, "--no-progress", "--out", tmp_path / "whole", timeout=1200)
    outs = [p.communicate(timeout=1200)[0] for p in procs]
    assert whole.returncode == 0, explain(whole)
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-3000:]
    suite = tmp_path / "out" / "libero_spatial"
    ids = [[r["init_state_id"] for r in map(json.loads, (suite / f"shard-{i}-of-2/episodes.jsonl").read_text()
                                            .splitlines())] for i in range(2)]
    assert ids == [[0, 0], [1, 1]]  # (task 0, state 0), (task 1, state 0) | (task 0, state 1), (task 1, state 1)
    proc = run_cli("eval", "--merge", suite)
    assert proc.returncode == 0, explain(proc)
    merged = json.loads((suite / "results.json").read_text())
    want = json.loads((tmp_path / "whole/results.json").read_text())
    keys = (*RECORD_KEYS, "task_id", "init_state_id", "suite")
    assert [[e[k] for k in keys] for e in merged["episodes"]] == [[e[k] for k in keys] for e in want["episodes"]]
    assert merged["table"] == want["table"] and merged["protocol"] == want["protocol"]


class _SpeedActor:
    """Toward +x at a speed set by the goal's y (random per seed): some episodes reach the far goal in
    time, at different steps, so success and length vary from episode to episode."""

    def reset(self, num_envs: int) -> None:
        self.num_envs = num_envs

    def act(self, observations, envs):
        import numpy as np

        actions = np.zeros((len(envs), 3), np.float32)
        for i in observations.active:
            actions[i, 0] = 0.1 + 10.0 * abs(envs[i].goal[1])
        return actions

    def episode_info(self, env_index: int) -> dict:
        return {}


def test_a_registered_environment_shards_into_the_records_of_one_run(tmp_path):
    """The shared runner (an outside environment, an actor): 3 shards of 2 tasks x 5 episodes in waves of 2."""
    from pointact.envs.base import EvalProtocol
    from pointact.eval import evaluate

    protocol = EvalProtocol(episodes_per_task=5, parallel_envs=2, max_steps=20, videos_per_task=1)
    env = "toy_reach.env:toy-reach"
    whole = evaluate(_SpeedActor(), env, protocol=protocol, out_dir=tmp_path / "whole", progress=False)
    far = [e for e in whole["episodes"] if e["task"] == "far"]
    assert 0 < sum(e["success"] for e in far) < len(far) and len({e["steps"] for e in far}) > 2  # outcomes vary
    parts = [evaluate(_SpeedActor(), env, protocol=protocol, out_dir=tmp_path / "sharded", progress=False,
                      shard=f"{i}/3") for i in range(3)]
    # the work list: near's waves [0, 1] [2, 3] [4], then far's: shard I runs waves I and I + 3
    assert [[(e["task"], e["seed"] % 10_000) for e in p["episodes"]] for p in parts] == [
        [("near", 0), ("near", 1), ("far", 0), ("far", 1)], [("near", 2), ("near", 3), ("far", 2), ("far", 3)],
        [("near", 4), ("far", 4)]]
    merged = merge_shards(tmp_path / "sharded")
    assert merged["episodes"] == whole["episodes"]
    assert {t: {k: v for k, v in b.items() if k != "videos"} for t, b in merged["tasks"].items()} == {
        t: {k: v for k, v in b.items() if k != "videos"} for t, b in whole["tasks"].items()}
    assert [[Path(v).name for v in b["videos"]] for b in merged["tasks"].values()] == [
        [Path(v).name for v in b["videos"]] for b in whole["tasks"].values()]
    assert merged["shards"]["checkpoint_sha256"] is None  # an actor, no checkpoint files
    with pytest.raises(ValueError, match=r"pass out_dir"):
        evaluate(_SpeedActor(), env, protocol=protocol, shard="0/2")


@pytest.mark.slow
@pytest.mark.sim
def test_a_shard_over_worker_processes_keeps_the_records(sharded_run, tmp_path):
    """``--workers 2`` inside a shard: its tasks' waves go to two spawned processes, the records stay one run's."""
    root, _ = sharded_run
    proc = run_cli("eval", root / "ckpt", *EVAL, "--workers", "2", "--shard", "1/2", "--out", tmp_path / "out")
    assert proc.returncode == 0, explain(proc)
    part = json.loads((tmp_path / "out/shard-1-of-2/results.json").read_text())
    want = json.loads((root / "sharded/shard-1-of-2/results.json").read_text())
    assert part["workers"] == 2 and _records(part) == _records(want)
    shutil.copytree(root / "sharded/shard-0-of-2", tmp_path / "out/shard-0-of-2")
    whole = json.loads((root / "whole/results.json").read_text())
    assert _records(merge_shards(tmp_path / "out")) == _records(whole)
