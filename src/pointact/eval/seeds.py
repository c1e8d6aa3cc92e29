"""Training-seed spread: the same config trained with K seeds, each evaluated on the same unseen episodes.

One evaluation of one training run at 20 episodes per task carries a ~±20-point Wilson interval,
and training draws of the small demo differ by tens of points on the puck tasks, so a quality
change is only told apart from the noise over several training seeds. :func:`summarize_seeds`
turns the per-seed results of :func:`pointact.eval.evaluate` (``{"tasks": {task: {"successes",
"trials", "rate", ...}}, ...}``) into, per task and for the task mean:

- ``rates``: each seed's success rate;
- ``mean`` / ``sd``: their mean and sample standard deviation (``ddof=1``; 0 for one seed) — the
  spread between training draws;
- ``sem``: ``sd / sqrt(K)``, the standard error of the seed mean;
- ``pooled``: all seeds' episodes pooled, with the 95% Wilson interval (:func:`wilson_interval`).
  It treats every episode as independent, so it covers the evaluation noise only, not the spread
  between training draws: read it next to ``sd``.

:func:`format_seeds_table` prints them; ``pointact bench seeds`` (:mod:`pointact.cli.bench`) runs
the trainings and evaluations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from pointact.eval.stats import wilson_interval

__all__ = ["format_seeds_table", "summarize_seeds"]


def _row(rates: list[float], successes: int, trials: int) -> dict[str, Any]:
    low, high = wilson_interval(successes, trials)
    k = len(rates)
    sd = float(np.std(rates, ddof=1)) if k > 1 else 0.0
    return {"rates": [float(r) for r in rates], "mean": float(np.mean(rates)), "sd": sd, "sem": sd / math.sqrt(k),
            "min": float(min(rates)), "max": float(max(rates)),
            "pooled": {"successes": successes, "trials": trials, "rate": successes / trials if trials else 0.0,
                       "ci_low": low, "ci_high": high}}


def summarize_seeds(results: Sequence[dict[str, Any]], seeds: Sequence[int]) -> dict[str, Any]:
    """Per-task and mean-of-tasks statistics over training seeds (see the module docstring).

    ``results[i]`` is the evaluation of the run trained with ``seeds[i]``; every one must hold the
    same tasks with the same episode count (the same unseen episodes), else ``ValueError``.
    """
    if not results or len(results) != len(seeds):
        raise ValueError(f"summarize_seeds needs one result per seed, got {len(results)} results for seeds {list(seeds)}")
    tasks = list(results[0]["tasks"])
    for seed, r in zip(seeds, results):
        if list(r["tasks"]) != tasks:
            raise ValueError(f"seed {seed} was evaluated on tasks {list(r['tasks'])}, seed {seeds[0]} on {tasks}: "
                             "every seed must be evaluated on the same tasks and episodes")
        for t in tasks:
            if r["tasks"][t]["trials"] != results[0]["tasks"][t]["trials"]:
                raise ValueError(f"{t}: seed {seed} has {r['tasks'][t]['trials']} evaluation episodes, seed {seeds[0]} "
                                 f"{results[0]['tasks'][t]['trials']}; evaluate every seed on the same episodes")
    out: dict[str, Any] = {"seeds": [int(s) for s in seeds], "tasks": {}}
    for t in tasks:
        rows = [r["tasks"][t] for r in results]
        out["tasks"][t] = _row([x["rate"] for x in rows], sum(int(x["successes"]) for x in rows),
                               sum(int(x["trials"]) for x in rows))
    means = [float(np.mean([r["tasks"][t]["rate"] for t in tasks])) for r in results]
    out["mean"] = _row(means, sum(out["tasks"][t]["pooled"]["successes"] for t in tasks),
                       sum(out["tasks"][t]["pooled"]["trials"] for t in tasks))
    return out


def format_seeds_table(summary: dict[str, Any]) -> str:
    """Per task: every seed's rate, mean ± sd over the seeds, and the pooled rate with its 95% Wilson interval."""
    seeds = summary["seeds"]
    names = [*summary["tasks"], "mean"]
    width = max(12, *(len(t) + 1 for t in names))
    head = f"{'task':<{width}}" + "".join(f"{'seed ' + str(s):>9}" for s in seeds) + f"{'mean ± sd':>14}" \
        f"{'pooled [95% Wilson]':>24}"
    lines = [head, "-" * len(head)]
    for t in names:
        r = summary["tasks"][t] if t != "mean" else summary["mean"]
        p = r["pooled"]
        pooled = f"{100 * p['rate']:.0f}% [{100 * p['ci_low']:.0f},{100 * p['ci_high']:.0f}] n={p['trials']}"
        lines.append(f"{t:<{width}}" + "".join(f"{100 * v:>8.0f}%" for v in r["rates"])
                     + f"{100 * r['mean']:>8.0f} ± {100 * r['sd']:<3.0f}" + f"{pooled:>24}")
    return "\n".join(lines)
