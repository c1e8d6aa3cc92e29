"""`pointact serve CHECKPOINT`: serve a saved policy on the openpi websocket protocol.

Binds 127.0.0.1 unless ``--host`` says otherwise; ``--api-key`` (or ``POINTACT_API_KEY``) makes
every client send ``Authorization: Api-Key <key>`` (an empty key is refused: it would silently
turn authentication off). Stops cleanly on SIGINT / SIGTERM (exit 0). Exit codes: 2 for invalid
options, 1 when the checkpoint cannot be loaded (one line on stderr; ``pointact -v serve`` shows
the traceback).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="a checkpoint directory (config.json, model.safetensors, processor.json)")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1; 0.0.0.0 = all interfaces)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (0 = any free port; see --ready-file)")
    parser.add_argument(
        "--api-key", default=None,
        help="require 'Authorization: Api-Key <key>' (default: $POINTACT_API_KEY, else no key)",
    )
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda:0")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--max-frame-mb", type=float, default=64.0, help="largest request frame in MiB (default 64)")
    parser.add_argument("--max-points", type=int, default=1_000_000, help="largest ready point cloud accepted")
    parser.add_argument(
        "--max-pixels", type=int, default=4 * 1024 * 1024,
        help="pixels of all cameras of one request together (default 4194304 = 2048 x 2048)",
    )
    parser.add_argument("--max-connections", type=int, default=16, help="concurrent clients (more get HTTP 503)")
    parser.add_argument(
        "--idle-timeout", type=float, default=600.0,
        help="close a connection that sends no request for this many seconds (default 600; 0 = never)",
    )
    parser.add_argument(
        "--tracebacks", choices=("auto", "on", "off"), default="auto",
        help="send the server traceback in error frames (auto: only when bound to loopback)",
    )
    parser.add_argument("--ready-file", default=None, help="write {host, port, pid} JSON here once listening")
    parser.add_argument(
        "--vlm-reuse-s", type=float, default=0.0,
        help="reuse the frozen VLM's tokens for up to this many seconds while the instruction is unchanged "
             "(0 = encode every request; the expert runs every request either way)",
    )


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def send_tracebacks(choice: str, host: str) -> bool:
    """``--tracebacks``: ``on`` / ``off``, or ``auto`` = on only when bound to a loopback address
    (a traceback tells a remote client about the server's files and code)."""
    return {"on": True, "off": False, "auto": host in LOOPBACK_HOSTS}[choice]


def _option_error(args: argparse.Namespace) -> str | None:
    """The first invalid option value, as the message to print, or None."""
    for flag, value in (("--idle-timeout", args.idle_timeout), ("--vlm-reuse-s", args.vlm_reuse_s),
                        ("--max-frame-mb", args.max_frame_mb)):
        if not math.isfinite(value):
            return f"{flag} must be a finite number, got {value}"
    if args.idle_timeout < 0:
        return f"--idle-timeout must be >= 0 seconds (0 = never), got {args.idle_timeout}"
    if args.vlm_reuse_s < 0:
        return f"--vlm-reuse-s must be >= 0 seconds (0 = encode every request), got {args.vlm_reuse_s}"
    if args.threads is not None and args.threads < 1:
        return f"--threads must be >= 1 (or left out for torch's choice), got {args.threads}"
    if not args.max_frame_mb > 0:
        return f"--max-frame-mb must be > 0 MiB, got {args.max_frame_mb}"
    return None


def _fail(message: str, code: int) -> int:
    print(f"pointact serve: {message}", file=sys.stderr)  # noqa: T201 - CLI error line
    return code


def run(args: argparse.Namespace) -> int:
    from pointact.data.inference import InferencePolicy
    from pointact.serve import PolicyCheckpointRunner, PolicyServer, ServeLimits, ServerConfig

    api_key, source = args.api_key, "--api-key"
    if api_key is None:
        api_key, source = os.environ.get("POINTACT_API_KEY"), "POINTACT_API_KEY"
    if api_key is not None and not api_key.strip():
        return _fail(
            f"{source} is empty, which would serve without authentication; give a key of at least 8 characters, "
            "or leave both --api-key and POINTACT_API_KEY unset for no key",
            2,
        )
    problem = _option_error(args)
    if problem is not None:
        return _fail(problem, 2)
    loopback = args.host in LOOPBACK_HOSTS
    tracebacks = send_tracebacks(args.tracebacks, args.host)
    try:
        limits = ServeLimits(
            max_frame_bytes=int(args.max_frame_mb * 1024 * 1024), max_points=args.max_points, max_pixels=args.max_pixels
        )
        config = ServerConfig(
            host=args.host, port=args.port, api_key=api_key, limits=limits,
            max_connections=args.max_connections, send_tracebacks=tracebacks,
            idle_timeout_s=args.idle_timeout or None,
        )
    except ValueError as err:
        return _fail(str(err), 2)
    logger.info("error frames %s the server traceback (--tracebacks %s)",
                "carry" if tracebacks else "do not carry", args.tracebacks)
    if not loopback and config.api_key is None:
        logger.warning("serving on %s without an API key: anyone who can reach this port can use the policy", args.host)
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    try:
        runner = PolicyCheckpointRunner(InferencePolicy.from_checkpoint(args.checkpoint, device=args.device))
    except (ValueError, OSError) as err:
        if getattr(args, "verbose", False):
            raise
        return _fail(f"cannot serve {args.checkpoint}: {err}", 1)
    if args.vlm_reuse_s > 0:
        from pointact.serve.vlm_reuse import VLMTokenReuse

        runner.vlm_reuse = VLMTokenReuse(args.vlm_reuse_s)
    PolicyServer(runner, config).serve_forever(ready_file=args.ready_file)
    return 0
