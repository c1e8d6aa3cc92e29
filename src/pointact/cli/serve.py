"""`pointact serve CHECKPOINT`: serve a saved policy on the openpi websocket protocol.

Binds 127.0.0.1 unless ``--host`` says otherwise; ``--api-key`` (or ``POINTACT_API_KEY``) makes
every client send ``Authorization: Api-Key <key>``. Stops cleanly on SIGINT / SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import os

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="a save_pretrained directory (config.json + model.safetensors)")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1; 0.0.0.0 = all interfaces)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (0 = any free port; see --ready-file)")
    parser.add_argument(
        "--api-key", default=os.environ.get("POINTACT_API_KEY"),
        help="require 'Authorization: Api-Key <key>' (default: $POINTACT_API_KEY, else no key)",
    )
    parser.add_argument("--cameras", default=None, help="comma-separated camera names in training order (default: from the checkpoint)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda:0")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--max-frame-mb", type=float, default=64.0, help="largest request frame in MiB (default 64)")
    parser.add_argument("--max-points", type=int, default=1_000_000, help="largest ready point cloud accepted")
    parser.add_argument("--max-connections", type=int, default=16, help="concurrent clients (more get HTTP 503)")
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


def run(args: argparse.Namespace) -> int:
    from pointact.serve import PolicyServer, ServeLimits, ServerConfig
    from pointact.serve.policy_runner import load_runner

    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    if not args.max_frame_mb > 0:
        raise ValueError(f"--max-frame-mb must be > 0, got {args.max_frame_mb}")
    limits = ServeLimits(max_frame_bytes=int(args.max_frame_mb * 1024 * 1024), max_points=args.max_points)
    loopback = args.host in ("127.0.0.1", "localhost", "::1")
    tracebacks = {"on": True, "off": False, "auto": loopback}[args.tracebacks]
    config = ServerConfig(
        host=args.host, port=args.port, api_key=args.api_key or None, limits=limits,
        max_connections=args.max_connections, send_tracebacks=tracebacks,
    )
    if not loopback and config.api_key is None:
        logger.warning("serving on %s without an API key: anyone who can reach this port can use the policy", args.host)
    cameras = tuple(c.strip() for c in args.cameras.split(",") if c.strip()) if args.cameras else None
    runner = load_runner(args.checkpoint, cameras=cameras, device=args.device)
    if args.vlm_reuse_s < 0:
        raise ValueError(f"--vlm-reuse-s must be >= 0 seconds, got {args.vlm_reuse_s}")
    if args.vlm_reuse_s > 0:
        from pointact.serve.vlm_reuse import VLMTokenReuse

        runner.vlm_reuse = VLMTokenReuse(args.vlm_reuse_s)
    PolicyServer(runner, config).serve_forever(ready_file=args.ready_file)
    return 0
