"""The one results writer of the evaluation harnesses: ``results.json``, the chart, the videos.

``results.json`` (:func:`build_results`):

- ``tasks[task]``: successes, trials, rate, 95% Wilson interval (:mod:`pointact.eval.stats`),
  ``seeds``, ``success_per_episode``, ``steps_per_episode`` and ``videos``;
- ``overall`` (all episodes pooled) and ``mean_success`` (mean of the task rates);
- ``episodes``: one record per episode (``task``, ``seed``, ``success``, ``steps``,
  ``instruction`` and the actor's ``episode_info``);
- ``protocol``: the :class:`pointact.eval.rollout.EvalProtocol` that ran (plus benchmark fields);
- ``env``: the benchmark name, the evaluated ``tasks`` and the environment settings;
- ``label``, ``wall_s`` and what the harness adds (``checkpoint``, ``chart``).

:class:`EpisodeLog` is the resumable per-episode JSONL of long benchmarks (LIBERO, RLBench).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointact.eval.stats import SuccessStats

logger = logging.getLogger(__name__)

__all__ = ["EpisodeLog", "build_results", "format_results_table", "save_episode_videos", "write_results"]


def _task_block(records: Sequence[Mapping[str, Any]], videos: Sequence[str] = ()) -> dict[str, Any]:
    stats = SuccessStats.from_outcomes([bool(r["success"]) for r in records])
    return {
        **stats.to_dict(),
        "seeds": [int(r["seed"]) for r in records],
        "success_per_episode": [bool(r["success"]) for r in records],
        "steps_per_episode": [int(r["steps"]) for r in records],
        "videos": list(videos),
    }


def build_results(episodes: Iterable[Mapping[str, Any]], *, label: str, protocol: Mapping[str, Any],
                  env: Mapping[str, Any], videos: Mapping[str, Sequence[str]] | None = None,
                  **extra: Any) -> dict[str, Any]:
    """The results dict of per-episode records (dicts with ``task``, ``seed``, ``success``, ``steps``).

    Tasks keep the order of their first episode. ``env`` gets ``tasks`` (the evaluated ones)
    filled in; ``extra`` keys are added at the top level.
    """
    episodes = [dict(e) for e in episodes]
    by_task: dict[str, list[dict[str, Any]]] = {}
    for e in episodes:
        by_task.setdefault(str(e["task"]), []).append(e)
    tasks = {t: _task_block(rs, (videos or {}).get(t, ())) for t, rs in by_task.items()}
    overall = SuccessStats.from_outcomes([bool(e["success"]) for e in episodes])
    return {
        "label": label,
        "tasks": tasks,
        "mean_success": float(np.mean([t["rate"] for t in tasks.values()])) if tasks else 0.0,
        "overall": overall.to_dict(),
        "protocol": dict(protocol),
        "env": {**env, "tasks": list(by_task)},
        "episodes": episodes,
        **extra,
    }


def write_results(results: dict[str, Any], out_dir: str | Path, *, chart: bool = True,
                  chart_title: str = "success rate (95% Wilson CI)") -> dict[str, Any]:
    """Write ``results.json`` and (``chart``) ``success.png`` into ``out_dir``; returns ``results``
    with ``chart`` set to the PNG's path."""
    from pointact.eval.plots import save_success_chart

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if chart and results["tasks"]:
        o = results["overall"]
        rows = {**results["tasks"], "mean": {"rate": results["mean_success"], "ci_low": o["ci_low"],
                                            "ci_high": o["ci_high"], "trials": o["trials"]}}
        results["chart"] = str(save_success_chart({results["label"]: rows}, out / "success.png", title=chart_title))
    (out / "results.json").write_text(json.dumps(results, indent=2))
    return results


def save_episode_videos(records: Iterable[Any], out_dir: str | Path, *, every: int = 2, fps: float = 20.0,
                        suffix: str = ".gif") -> dict[str, list[str]]:
    """Write the recorded frames of :class:`~pointact.eval.rollout.EpisodeRecord` s as
    ``videos/<task>_seed<seed>_<success|fail><suffix>`` (every ``every``-th frame); paths per task."""
    from pointact.eval.plots import save_video

    paths: dict[str, list[str]] = {}
    for r in records:
        if r.frames:
            tag = "success" if r.success else "fail"
            name = f"{r.task}_seed{r.seed}_{tag}{suffix}".replace(" ", "_").replace("/", "_")
            path = save_video(r.frames[::every], Path(out_dir) / "videos" / name, fps=fps)
            paths.setdefault(r.task, []).append(str(path))
    return paths


def format_results_table(results: Mapping[str, Any]) -> str:
    """A plain-text table: task, successes/trials, rate and 95% CI, plus the mean."""
    width = max([24, *(len(t) + 1 for t in results["tasks"])])
    lines = [f"{'task':<{width}} {'success':>9} {'rate':>6}   95% CI", "-" * (width + 28)]
    for task, r in results["tasks"].items():
        lines.append(f"{task:<{width}} {r['successes']:>4}/{r['trials']:<4} {100 * r['rate']:>5.0f}%  "
                     f"[{100 * r['ci_low']:.0f}, {100 * r['ci_high']:.0f}]")
    o = results["overall"]
    lines.append("-" * (width + 28))
    lines.append(f"{'mean':<{width}} {o['successes']:>4}/{o['trials']:<4} {100 * results['mean_success']:>5.0f}%  "
                 f"[{100 * o['ci_low']:.0f}, {100 * o['ci_high']:.0f}]")
    return "\n".join(lines)


class EpisodeLog:
    """Finished episodes as JSON lines (flushed one by one), so an interrupted evaluation resumes."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def load(self) -> list[dict[str, Any]]:
        """The records written so far (a line cut by an interruption is skipped: that episode reruns)."""
        if not self.path.is_file():
            return []
        done = []
        for line in self.path.read_text().splitlines():
            line = line.strip()
            if not line:
                continue
            try:
                done.append(json.loads(line))
            except json.JSONDecodeError:
                logger.warning("ignoring a truncated line in %s", self.path)
        return done

    def append(self, record: Mapping[str, Any]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            f.write(json.dumps(dict(record)) + "\n")
            f.flush()
