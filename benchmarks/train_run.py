"""The whole trainer, baseline against this checkout: ``pointact train`` of the demo experiment on a collected
store, the code of a git revision against this checkout, in alternating child processes.

``benchmarks/train_step.py`` times the model's step on replayed batches; this times what a user
waits for, data loading, thread policy, allocator and frame cache included. Each round runs, one
after the other on the same store subset (``--every``: every k-th episode, so the first pass over
the frames is short and the steps after it count):

- ``before, pointact train``: the revision's ``python -m pointact.cli.main train`` (its sources
  unpacked with ``git archive`` and put first on ``PYTHONPATH``; glibc malloc untouched), as a user
  ran the experiment outside the demo: torch's default threads beside the data worker;
- ``before, as make demo``: the same with one compute thread (``OMP_NUM_THREADS=1``), what that
  revision's ``pointact demo`` applied before training (``_limit_threads``);
- ``after``: this checkout's ``python -m pointact.cli.main train`` (it relaunches itself under
  mimalloc, sets its thread policy and hands the worker's frame cache over after the first pass).

``--same-env`` compares a later revision's code alone: ``--before REV`` then runs in the
environment of ``after`` (mimalloc, the thread policy of its own code).

The figures come from each run's ``metrics.jsonl`` (``perf/s_per_step``, evaluation and checkpoint
time excluded): the training time of all steps, the median step in the first pass over the frames
and after it. On a shared machine only the ratios of one run mean something.

    .venv/bin/python benchmarks/train_run.py --root outputs/demo/episodes --vlm-cache outputs/demo/vlm_cache
    .venv/bin/python benchmarks/train_run.py --root ... --vlm-cache ... --before f6890c5 --same-env
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BASELINE_COMMIT = "6a69752"


def _unpack(rev: str, into: Path) -> Path:
    """``src/`` of git revision ``rev`` under ``into``; returns the ``src`` directory."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "src"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into / "src"


def _variants(before_src: Path, rev: str, same_env: bool) -> dict[str, dict[str, str]]:
    """Environment of each variant's child process."""
    from pointact.train.malloc import allocator_env

    before = {**allocator_env("default"), "PYTHONPATH": str(before_src)}
    after = {k: v for k, v in allocator_env("mimalloc").items() if k != "PYTHONPATH"}
    if same_env:  # the code change alone: the revision run exactly as this checkout is
        return {f"{rev} (same env)": {**after, "PYTHONPATH": str(before_src)}, "after": after}
    return {
        "before, pointact train": before,
        "before, as make demo": {**before, "OMP_NUM_THREADS": "1"},
        "after": after,
    }


def _summary(metrics: Path, first_pass: int, log_every: int) -> dict[str, float]:
    rows = [json.loads(line) for line in metrics.read_text().splitlines() if "perf/s_per_step" in line]
    first = [r["perf/s_per_step"] for r in rows if r["step"] <= first_pass]
    after = [r["perf/s_per_step"] for r in rows if r["step"] - log_every >= first_pass]
    return {
        "train_s": sum(r["perf/s_per_step"] * log_every for r in rows),
        "first_pass_ms": 1000 * statistics.median(first) if first else float("nan"),
        "after_ms": 1000 * statistics.median(after) if after else float("nan"),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", required=True, help="the collected store (e.g. outputs/demo/episodes)")
    parser.add_argument("--vlm-cache", required=True, help="its VLM feature cache (e.g. outputs/demo/vlm_cache)")
    parser.add_argument("--experiment", default="metaworld_demo")
    parser.add_argument("--before", default=BASELINE_COMMIT, help="git revision of 'before'")
    parser.add_argument("--every", type=int, default=5, help="train on every k-th episode")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--same-env", action="store_true",
                        help="run --before exactly as this checkout (mimalloc, its own thread policy): the code change alone")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "train_run.json")
    args = parser.parse_args()

    from pointact.data.store import EpisodeStore

    log_every, batch = 25, 16  # the demo experiment's
    lengths = EpisodeStore(args.root).episode_lengths[:: args.every]
    episodes = ",".join(str(e) for e in range(0, len(lengths) * args.every, args.every))
    first_pass = math.ceil(int(lengths.sum()) / batch)  # steps of one pass over the frames
    results: dict[str, list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="pointact-train-run-") as tmp:
        variants = _variants(_unpack(args.before, Path(tmp)), args.before, args.same_env)
        for round_ in range(args.rounds):
            numbered = list(enumerate(variants.items()))
            for i, (name, env) in numbered if round_ % 2 == 0 else numbered[::-1]:  # drift hits all alike
                out = Path(tmp) / f"round{round_}_variant{i}"
                cmd = [sys.executable, "-m", "pointact.cli.main", "train", args.experiment,
                       f"--data.root={args.root}", f"--vlm_cache_dir={args.vlm_cache}", f"--output_dir={out}",
                       f"--steps={args.steps}", "--logger=none", "--ckpt_every=1000000", f"--log_every={log_every}",
                       f"--global_batch_size={batch}", f"--data.episodes=[{episodes}]"]
                t0 = time.perf_counter()
                proc = subprocess.run(cmd, env={**env, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}, cwd=REPO,
                                      capture_output=True, text=True)
                if proc.returncode != 0:
                    print(proc.stderr[-3000:], file=sys.stderr)
                    raise SystemExit(f"{name}: pointact train exited with {proc.returncode}")
                row = {**_summary(out / "metrics.jsonl", first_pass, log_every), "wall_s": time.perf_counter() - t0}
                results.setdefault(name, []).append(row)
                print(f"round {round_ + 1}/{args.rounds}  {name:24s} train {row['train_s']:6.1f} s  first pass "
                      f"{row['first_pass_ms']:5.0f} ms  after {row['after_ms']:5.0f} ms", flush=True)

    after_s = statistics.median(r["train_s"] for r in results["after"])
    print(f"\n{args.experiment}, {args.steps} steps on every {args.every}th episode (first pass: {first_pass} steps), "
          f"{args.rounds} alternating rounds, medians:")
    print(f"{'':24s} {'train s':>8s} {'first-pass step':>16s} {'step after it':>14s} {'÷ after':>9s}")
    table = {}
    for name, rows in results.items():
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
        table[name] = {**med, "speedup_of_after": med["train_s"] / after_s, "rounds": rows}
        print(f"{name:24s} {med['train_s']:8.1f} {med['first_pass_ms']:13.0f} ms {med['after_ms']:11.0f} ms "
              f"{med['train_s'] / after_s:8.2f}x")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"experiment": args.experiment, "before": args.before, "steps": args.steps,
                                     "every": args.every, "first_pass_steps": first_pass, "results": table}, indent=2))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
