"""The one evaluation entry point: :func:`evaluate` a checkpoint (or an actor) on a registered environment.

Every environment, built in or a plugin, is an :class:`pointact.envs.base.EnvSpec` in the one
registry (:func:`pointact.envs.base.register_env`): its factory, default tasks, the
:class:`~pointact.envs.base.EvalProtocol` it is evaluated under and, where its episodes need more
than the factory and the shared rollout loop, its runner (Meta-World: settings from the
checkpoint and worker processes, :func:`pointact.eval.metaworld.run_metaworld`; LIBERO: a resumable
episode log, :func:`pointact.eval.libero.run_libero`; RLBench: one CoppeliaSim launch,
:func:`pointact.eval.rlbench.run_rlbench`). :func:`run_registered` is the runner of every other
environment. Each runner lets :func:`pointact.eval.control.checkpoint_control` choose chunk or
keyframe control from the checkpoint. Each runner also runs one shard of its work list
(``shard=``, :mod:`pointact.eval.shard`) into ``<out_dir>/shard-I-of-N``;
:func:`pointact.eval.shard.merge_shards` joins the shards.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pointact.envs.base import EnvSpec, EvalProtocol, get_env_spec
from pointact.eval.shard import Shard, resolve_shard
from pointact.registry import import_string

__all__ = ["evaluate", "run_registered"]


def evaluate(policy: str | Path | Any, env: str | EnvSpec = "metaworld", tasks: Sequence[str] | None = None,
             protocol: EvalProtocol | None = None, *, out_dir: str | Path | None = None, device: str = "cpu",
             progress: bool = True, workers: int = 1, shard: Shard | str | None = None,
             **options: Any) -> dict[str, Any]:
    """Evaluate ``policy`` on the registered environment ``env``; returns the results dict
    (:func:`pointact.eval.results.build_results`), also written to ``out_dir`` when given.

    Args:
        policy: a checkpoint directory (``save_pretrained``), or an actor
            (:class:`pointact.eval.rollout.Actor`) run as it is, in this process.
        env: a registered name, ``"package.module:name"`` (the module registers it), or its spec.
        tasks: task names (a single name is one task; default: the spec's).
        protocol: episodes, step limit, parallel envs, seeds (default: the spec's protocol).
        workers: processes the episodes are spread over (Meta-World, LIBERO).
        shard: run only shard ``I/N`` of the work list (a :class:`~pointact.eval.shard.Shard`,
            ``"I/N"`` or ``"auto"``: :func:`pointact.eval.shard.resolve_shard`) into
            ``<out_dir>/shard-I-of-N``; the results carry a ``shard`` block, and
            :func:`pointact.eval.shard.merge_shards` joins the ``N`` shards. ``0/1``: the whole list.
        options: the runner's own settings (Meta-World: ``env_config`` a ``MetaWorldEnvConfig``,
            ``max_keyframes``; LIBERO: ``suite``, ``smoke``, ``cameras``, ``image_size``, ...).
    """
    spec = env if isinstance(env, EnvSpec) else get_env_spec(str(env))
    if isinstance(tasks, str):
        tasks = [tasks]
    runner = spec.runner or run_registered
    if isinstance(runner, str):
        runner = import_string(runner)
    if isinstance(shard, str):
        shard = resolve_shard(shard)
    if shard is not None and shard.count > 1:
        if out_dir is None:
            raise ValueError(f"shard {shard} writes its results for the merge: pass out_dir (--out), the directory "
                             "every shard and the merge share")
        if "shard" not in inspect.signature(runner).parameters:
            raise ValueError(f"the runner of environment {spec.name!r} cannot run a shard (it takes no shard= "
                             "argument); evaluate it unsharded")
        out_dir = Path(out_dir) / shard.dirname
        options["shard"] = shard
    return runner(policy, spec, tasks, protocol or spec.protocol, out_dir=out_dir, device=device, progress=progress,
                  workers=workers, **options)


def run_registered(policy: str | Path | Any, spec: EnvSpec, tasks: Sequence[str] | None, protocol: EvalProtocol, *,
                   out_dir: str | Path | None = None, device: str = "cpu", progress: bool = True, workers: int = 1,
                   shard: Shard | None = None, **options: Any) -> dict[str, Any]:
    """The shared runner: ``spec.factory`` environments in waves of ``protocol.parallel_envs``
    through :func:`pointact.eval.rollout.evaluate_episodes`, in this process (``shard``: its waves
    of the work list only)."""
    from pointact.eval.rollout import evaluate_episodes, work_waves
    from pointact.eval.shard import shard_block

    if options:
        raise ValueError(f"environment {spec.name!r} takes no options {sorted(options)} (they are the built-in "
                         "benchmarks' settings)")
    if workers != 1:
        raise ValueError(f"environment {spec.name!r} runs in one process; workers are implemented for metaworld "
                         "and libero")
    tasks = list(tasks or spec.tasks)
    if not tasks:
        raise ValueError(f"environment {spec.name!r} was registered without default tasks; pass tasks (--tasks)")
    control = None
    if isinstance(policy, (str, Path)):
        from pointact.data.inference import InferencePolicy
        from pointact.eval.control import checkpoint_control

        model = InferencePolicy.from_checkpoint(policy, device=device)
        control = checkpoint_control(model, n_action_steps=protocol.n_action_steps)
        actor, label, extra = control.make_actor(model), control.label, {**control.results, "checkpoint": str(policy)}
    else:
        actor, label, extra = policy, "policy", {}
    title = f"{spec.name} success rate (95% Wilson CI)"
    waves = None
    if shard is not None:
        work = work_waves(tasks, protocol)
        waves = shard.select(work)
        extra["shard"] = shard_block(shard, [w.keys() for w in work], policy if control is not None else None,
                                     chart_title=title)
    results = evaluate_episodes(spec.factory, tasks, actor, protocol, env={"benchmark": spec.name}, out_dir=out_dir,
                                label=label, progress=progress, chart_title=title, waves=waves, **extra)
    if control is not None and control.kind == "keyframe":
        from pointact.eval.keyframe import finish_keyframe_results

        finish_keyframe_results(results, out_dir)
    return results
