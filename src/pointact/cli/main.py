"""The ``pointact`` command line.

Each subcommand lives in its own module ``pointact.cli.<name>`` exposing
``add_arguments(parser)`` and ``run(args) -> int``; modules are imported only when their
command runs, so ``pointact --help`` stays fast and optional extras load on demand.

:func:`entry` (the ``pointact`` script and ``python -m pointact.cli.main``) first re-executes the
process with mimalloc preloaded where it is installed (:mod:`pointact.train.malloc`); :func:`main`
is the same command line without that, for callers inside a running interpreter.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

#: what ``pointact --help`` prints above the commands (plain text: argparse shows it as written)
DESCRIPTION = ("PointACT: collect demonstrations, train, evaluate and serve 3D-aware VLA policies. "
               "Run `pointact COMMAND --help` for the options of a command.")

# command name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("pointact.cli.demo", "collect Meta-World demos, train a small PointACT, evaluate, plot"),
    "collect": ("pointact.cli.collect", "record scripted expert demonstrations into an episode store"),
    "train": ("pointact.cli.train", "train a policy from a named experiment config (+ overrides)"),
    "eval": ("pointact.cli.eval", "evaluate a checkpoint in a simulator (metaworld, libero, rlbench)"),
    "serve": ("pointact.cli.serve", "serve a checkpoint on the openpi websocket protocol"),
    "import": ("pointact.cli.import_", "import LIBERO / RLBench / LeRobot datasets into an episode store"),
    "inspect": ("pointact.cli.inspect", "summarise an episode store and render point clouds to PNG"),
    "bench": ("pointact.cli.bench", "benchmarks that need the whole stack (e.g. `bench ablation`)"),
    "export": ("pointact.cli.export", "write an episode store as a LeRobot v3.0 dataset (RGB-D, cameras, stats)"),
    "viz": ("pointact.cli.viz", "3-D viewer (rerun): RGB-D views, the policy's cloud, state/action chunks, predictions"),
    "probe": ("pointact.cli.probe", "does a policy use the cloud? R² per action dim, saliency per object, displacement"),
}


def _requested_command(argv: list[str]) -> str | None:
    """The first positional argument: the command whose arguments must be defined."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    requested = _requested_command(argv)
    parser = argparse.ArgumentParser(prog="pointact", description=DESCRIPTION)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text)
        sub_parser.set_defaults(_module=module_name)
        # Argument definitions are imported lazily: only for the command being parsed.
        if name == requested:
            importlib.import_module(module_name).add_arguments(sub_parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    from pointact.registry import load_plugins

    argv = sys.argv[1:] if argv is None else list(argv)
    load_plugins()  # policies / experiments / environments of other packages ($POINTACT_PLUGINS, entry points)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    if args.command is None:
        parser.print_help()
        return 2
    log = logging.getLogger(__name__)
    if log.isEnabledFor(logging.DEBUG):  # (-v) reads /proc/self/maps: not on every command's start
        from pointact.train.malloc import describe_allocator

        log.debug(describe_allocator())
    module = importlib.import_module(args._module)
    return int(module.run(args) or 0)


def entry() -> None:
    """The ``pointact`` console script: mimalloc preloaded (one re-exec, before anything else), then :func:`main`."""
    from pointact.train.malloc import relaunch_with_mimalloc

    try:
        relaunch_with_mimalloc()
    except ValueError as exc:  # a bad POINTACT_MALLOC
        sys.exit(f"pointact: {exc}")
    sys.exit(main())


if __name__ == "__main__":
    entry()
