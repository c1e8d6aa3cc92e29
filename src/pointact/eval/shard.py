"""Sharded evaluation: one benchmark's work list split over processes or machines, and the merge.

A benchmark's **work list** is the ordered list of its units of work: a Meta-World (or registered
environment) wave of ``parallel_envs`` episodes of one task run in lockstep, a LIBERO episode
(task, init state), an RLBench episode (task, seed). Shard ``I`` of ``N`` (:class:`Shard`) runs
the units ``I, I + N, I + 2N, ...`` of the list, each with the seeds / init state it has in the
unsharded run; Meta-World waves stay whole, so every episode is batched with the same episodes as
in one process, and a deterministic policy gives the same records bit for bit.

A shard writes ``<out>/shard-I-of-N/`` (``results.json`` over its own episodes, plus what the
runner writes: LIBERO's and RLBench's resumable ``episodes.jsonl``, videos); its ``results.json``
carries a ``shard`` block: ``index``, ``count``, the full ``work`` list (each unit the
``[task, seed]`` keys of its episodes), its ``work_sha256`` and ``checkpoint_sha256`` (the
checkpoint's files, so copies of one checkpoint on several machines match). :func:`merge_shards`
checks that the shards belong together and writes the merged ``<out>/results.json`` and chart, with
the episodes in work-list order: the records of an unsharded run.

:func:`resolve_shard` reads ``I/N`` from the command line, or from the launcher: a SLURM job array
(``SLURM_ARRAY_TASK_ID`` / ``SLURM_ARRAY_TASK_COUNT``) or ``torchrun`` / ``accelerate launch``
(``RANK`` / ``WORLD_SIZE``), the launchers of :mod:`pointact.train`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

logger = logging.getLogger(__name__)

__all__ = ["SHARD_DIR_GLOB", "Shard", "checkpoint_sha256", "merge_shard_results", "merge_shards", "resolve_shard",
           "shard_block"]

T = TypeVar("T")

#: the shard directories inside an evaluation's output directory
SHARD_DIR_GLOB = "shard-*-of-*"
_SHARD_DIR = re.compile(r"^shard-(\d+)-of-(\d+)$")
#: the checkpoint files that decide what a policy does (weights, architecture, observation processing)
CHECKPOINT_FILES = ("config.json", "processor.json", "model.safetensors")
#: results keys computed from the episodes (or per shard): rebuilt by the merge, not copied from a shard
_DERIVED_KEYS = frozenset({"label", "tasks", "mean_success", "overall", "protocol", "env", "episodes", "chart",
                           "shard", "wall_s", "table", "mean_wall_s_per_episode"})


@dataclass(frozen=True)
class Shard:
    """Shard ``index`` (0-based) of ``count``: the units ``index, index + count, ...`` of a work list."""

    index: int
    count: int

    def __post_init__(self) -> None:
        if self.count < 1 or not 0 <= self.index < self.count:
            raise ValueError(f"a shard is I/N with 0 <= I < N (0-based), got {self.index}/{self.count}")

    @classmethod
    def parse(cls, text: str) -> Shard:
        """``"I/N"`` (e.g. ``"0/4"``) as a shard."""
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
        if not m:
            raise ValueError(f"--shard takes I/N (shard I of N, 0-based, e.g. 0/4) or 'auto', got {text!r}")
        return cls(int(m.group(1)), int(m.group(2)))

    @property
    def dirname(self) -> str:
        """``shard-I-of-N``: the shard's directory inside the evaluation's output directory."""
        return f"shard-{self.index}-of-{self.count}"

    def select(self, units: Sequence[T]) -> list[T]:
        """This shard's units of the full work list ``units`` (every ``count``-th from ``index``),
        in their order."""
        return list(units[self.index :: self.count])

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def _env_int(environ: Mapping[str, str], name: str) -> int | None:
    value = environ.get(name)
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError as err:
        raise ValueError(f"${name}={value!r} is not an integer") from err


def _slurm_array_shard(environ: Mapping[str, str]) -> Shard | None:
    """The shard of a SLURM job array task (``--array=0-(N-1)``), or None outside an array."""
    task_id, count = _env_int(environ, "SLURM_ARRAY_TASK_ID"), _env_int(environ, "SLURM_ARRAY_TASK_COUNT")
    if task_id is None or count is None:
        return None
    first = _env_int(environ, "SLURM_ARRAY_TASK_MIN") or 0
    step = _env_int(environ, "SLURM_ARRAY_TASK_STEP") or 1
    index, rest = divmod(task_id - first, step)
    if rest or not 0 <= index < count:
        raise ValueError(f"SLURM array task {task_id} of {count} (min {first}, step {step}) is not shard I of N: "
                         "submit the array as a range (--array=0-N-1) or pass --shard I/N")
    return Shard(index, count)


def _launcher_shard(environ: Mapping[str, str]) -> Shard | None:
    """The shard of a ``torchrun`` / ``accelerate launch`` process (``RANK`` of ``WORLD_SIZE``), or None."""
    rank, world = _env_int(environ, "RANK"), _env_int(environ, "WORLD_SIZE")
    if rank is None or world is None:
        return None
    return Shard(rank, world)


def resolve_shard(text: str | None, environ: Mapping[str, str] | None = None) -> Shard | None:
    """The shard this process runs: ``"I/N"``; ``"auto"``: the SLURM array task, else the
    ``torchrun`` rank (an error when neither is set); ``None``: the whole work list. ``0/1`` is the
    whole list too. The launcher's variables are read only when asked (``auto``): an evaluation
    inside a SLURM array or a ``torchrun`` job that did not ask to be sharded runs whole."""
    environ = os.environ if environ is None else environ
    if text is None:
        return None
    if text.strip().lower() != "auto":
        return Shard.parse(text)
    slurm = _slurm_array_shard(environ)
    found = slurm if slurm is not None else _launcher_shard(environ)
    if found is None:
        raise ValueError("--shard auto reads SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT (a SLURM job array) or "
                         "RANK / WORLD_SIZE (torchrun, accelerate launch), and none is set; pass --shard I/N")
    source = "the SLURM array task" if slurm is not None else "RANK / WORLD_SIZE"
    logger.info("evaluating shard %s (from %s)", found, source)
    return found


# ------------------------------------------------------------------------------ the shard block
def _sha256(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def checkpoint_sha256(checkpoint: str | Path | None) -> str | None:
    """SHA-256 over a checkpoint directory's :data:`CHECKPOINT_FILES` (contents, not paths or
    times: copies of one checkpoint agree); None for an in-process actor."""
    if checkpoint is None:
        return None
    digest = hashlib.sha256()
    for name in CHECKPOINT_FILES:
        path = Path(checkpoint) / name
        if not path.is_file():
            continue
        digest.update(name.encode() + b"\0")
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def shard_block(shard: Shard, work: Sequence[Sequence[tuple[str, int]]], checkpoint: str | Path | None, *,
                chart_title: str | None = None) -> dict[str, Any]:
    """The ``shard`` block of a shard's ``results.json``: ``work`` is the full work list, each unit
    the ``(task, seed)`` keys of its episodes (the records' ``task`` and ``seed``); ``chart_title``:
    the title of the merged chart (the unsharded run's)."""
    units = [[[str(task), int(seed)] for task, seed in unit] for unit in work]
    if not units:
        raise ValueError("the work list is empty: nothing to shard")
    if shard.count > len(units):
        logger.warning("shard %s: the work list has only %d units, so shards %d..%d run nothing", shard, len(units),
                       len(units), shard.count - 1)
    return {"index": shard.index, "count": shard.count, "units": len(units),
            "episodes": sum(len(u) for u in units), "work_sha256": _sha256(units),
            "checkpoint_sha256": checkpoint_sha256(checkpoint), "chart_title": chart_title, "work": units}


# ------------------------------------------------------------------------------ the merge
def _first_difference(a: Any, b: Any, path: str = "") -> str:
    """Where two JSON values first differ, e.g. ``max_steps: 5 != 6``."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                return _first_difference(a.get(key), b.get(key), f"{path}{key}.")
        return ""
    return f"{path.rstrip('.') or 'value'}: {a!r} != {b!r}"


def merge_shard_results(shards: Sequence[Mapping[str, Any]], names: Sequence[str] | None = None) -> dict[str, Any]:
    """One results dict (:func:`pointact.eval.results.build_results`) from the results of all ``N``
    shards of one evaluation, in any order; ``names`` label them in errors (default ``shard-I-of-N``).

    The episodes come in work-list order, so the records are those of the unsharded run; ``wall_s``
    is the longest shard's, and ``shards`` holds the count, each shard's ``wall_s`` and the hashes. Raises
    ``ValueError`` for a shard given twice, a missing shard, shards of different work lists,
    protocols, environments or checkpoints, and a shard whose episodes are not its part of the work.
    """
    from pointact.eval.results import build_results, format_results_table

    if not shards:
        raise ValueError("no shard results to merge")
    names = list(names) if names is not None else [None] * len(shards)
    blocks = []
    for i, (res, name) in enumerate(zip(shards, names)):
        block = res.get("shard")
        if not isinstance(block, Mapping) or "work" not in block:
            raise ValueError(f"{name or f'results {i}'} is not a shard's results (no 'shard' block): merge the "
                             "results.json files that `pointact eval ... --shard I/N` wrote")
        blocks.append(block)
    names = [n or f"shard-{b['index']}-of-{b['count']}" for n, b in zip(names, blocks)]
    first, ref = shards[0], blocks[0]
    count = ref["count"]
    by_index: dict[int, int] = {}
    for i, (block, name) in enumerate(zip(blocks, names)):
        if block["count"] != count:
            raise ValueError(f"{name} is a shard of {block['count']}, {names[0]} one of {count}: merge the shards of "
                             "one run (same --shard N)")
        if block["work_sha256"] != ref["work_sha256"]:
            raise ValueError(f"{name} and {names[0]} split different work lists (tasks, episodes or seeds differ): "
                             "they are not shards of one evaluation")
        if block["checkpoint_sha256"] != ref["checkpoint_sha256"]:
            raise ValueError(f"{name} evaluated another checkpoint than {names[0]} ({shards[i].get('checkpoint')} "
                             f"!= {first.get('checkpoint')}, their files differ): evaluate one checkpoint in all shards")
        for key in ("protocol", "env", "label"):
            a = first.get(key) if key != "env" else {k: v for k, v in first["env"].items() if k != "tasks"}
            b = shards[i].get(key) if key != "env" else {k: v for k, v in shards[i]["env"].items() if k != "tasks"}
            if a != b:
                raise ValueError(f"{name} ran another {key} than {names[0]} ({_first_difference(b, a)}): run every "
                                 "shard with the same options")
        if block["index"] in by_index:
            raise ValueError(f"shard {block['index']}/{count} is given twice ({names[by_index[block['index']]]} and "
                             f"{name}): keep one of them")
        by_index[block["index"]] = i
    missing = sorted(set(range(count)) - set(by_index))
    if missing:
        raise ValueError(f"shards {', '.join(f'{m}/{count}' for m in missing)} are missing (found "
                         f"{', '.join(names)}): run them (`pointact eval ... --shard I/{count}`), then merge")
    first = shards[by_index[0]]  # shard 0 has units whenever the work list has: its extra keys are the run's
    work = [[tuple(key) for key in unit] for unit in ref["work"]]
    position = {key: p for p, key in enumerate(k for unit in work for k in unit)}
    episodes: dict[tuple[str, int], Mapping[str, Any]] = {}
    for index, i in sorted(by_index.items()):
        want = {k for unit in Shard(index, count).select(work) for k in unit}
        got = [(str(e["task"]), int(e["seed"])) for e in shards[i]["episodes"]]
        for key, e in zip(got, shards[i]["episodes"]):
            if key in episodes:
                raise ValueError(f"episode {key[0]!r} seed {key[1]} is in {names[i]} twice or in two shards: "
                                 "remove the duplicate record")
            episodes[key] = e
        if set(got) != want:
            extra, lost = sorted(set(got) - want), sorted(want - set(got))
            raise ValueError(f"{names[i]} holds other episodes than its part of the work list (missing {lost[:3]}, "
                             f"not its own {extra[:3]}): rerun it with --shard {index}/{count}")
    ordered = [episodes[key] for key in sorted(episodes, key=position.__getitem__)]
    videos: dict[str, list[str]] = {}
    for _, i in sorted(by_index.items()):
        for task, block in shards[i]["tasks"].items():
            videos.setdefault(task, []).extend(block.get("videos", []))
    order = list(dict.fromkeys(str(e["task"]) for e in ordered))
    extra = {k: v for k, v in first.items() if k not in _DERIVED_KEYS}
    env = {k: v for k, v in first["env"].items() if k != "tasks"}
    walls = [float(shards[i].get("wall_s", 0.0)) for _, i in sorted(by_index.items())]
    results = build_results(ordered, label=first["label"], protocol=first["protocol"], env=env,
                            videos={t: videos.get(t, []) for t in order}, **extra)
    results["wall_s"] = max(walls)
    results["shards"] = {"count": count, "wall_s": walls, "work_sha256": ref["work_sha256"],
                         "checkpoint_sha256": ref["checkpoint_sha256"]}
    if "mean_wall_s_per_episode" in first:
        per_episode = [float(e["wall_s"]) for e in ordered if "wall_s" in e]
        results["mean_wall_s_per_episode"] = sum(per_episode) / len(per_episode) if per_episode else 0.0
    if first.get("control") == "keyframe":
        from pointact.eval.keyframe import add_keyframe_stats

        add_keyframe_stats(results)
    if "table" in first and results["tasks"]:
        results["table"] = format_results_table(results)
    return results


def merge_shards(out_dir: str | Path, *, chart: bool = True) -> dict[str, Any]:
    """Merge the shards in ``<out_dir>/shard-I-of-N/`` (:func:`merge_shard_results`) into
    ``<out_dir>/results.json`` and, where the unsharded run draws one, the chart ``<out_dir>/success.png``;
    returns the merged results."""
    from pointact.eval.results import write_results

    out = Path(out_dir)
    if not out.is_dir():
        raise ValueError(f"{out} is not a directory; pass the --out of the sharded evaluation")
    dirs = sorted((d for d in out.glob(SHARD_DIR_GLOB) if d.is_dir() and _SHARD_DIR.match(d.name)),
                  key=lambda d: tuple(int(x) for x in _SHARD_DIR.match(d.name).groups()[::-1]))
    if not dirs:
        raise ValueError(f"{out} holds no shard directories ({SHARD_DIR_GLOB}); run `pointact eval ... --out {out} "
                         "--shard I/N` for every shard first")
    counts = sorted({int(_SHARD_DIR.match(d.name).group(2)) for d in dirs})
    if len(counts) > 1:
        raise ValueError(f"{out} holds shards of runs split {counts} ways: keep the directories of one run "
                         f"(shard-*-of-N for one N)")
    unfinished = [d.name for d in dirs if not (d / "results.json").is_file()]
    if unfinished:
        raise ValueError(f"{', '.join(unfinished)} in {out} have no results.json (still running, or stopped: rerun "
                         "them with the same --shard; LIBERO and RLBench shards resume from their episodes.jsonl)")
    shards = [json.loads((d / "results.json").read_text()) for d in dirs]
    results = merge_shard_results(shards, [d.name for d in dirs])
    benchmark = results["env"].get("benchmark", "")
    logger.info("merged %d shards of %s: %d episodes", len(shards), benchmark, len(results["episodes"]))
    title = shards[0]["shard"].get("chart_title")  # None: the unsharded run draws no chart (RLBench)
    return write_results(results, out, chart=chart and title is not None and bool(results["tasks"]),
                         chart_title=title or "")
