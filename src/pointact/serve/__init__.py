"""Websocket policy server on the openpi wire protocol.

``PolicyServer(runner, ServerConfig(...)).serve_forever()`` serves any :class:`PolicyRunner`;
``PolicyCheckpointRunner(InferencePolicy.from_checkpoint(checkpoint_dir))`` serves a saved
PointACT checkpoint. The observation
schema is documented in ``pointact.serve.schema`` (and README.md beside it); the client lives in
``pointact.client``; ``pointact.serve.process.ServerProcess`` runs a server in a child process.
"""

from pointact.serve.policy_runner import PolicyCheckpointRunner
from pointact.serve.runner import CallableRunner, PolicyRunner, RunnerInfo
from pointact.serve.schema import ObservationError, ObservationSpec, ServeLimits, validate_observation
from pointact.serve.server import PROTOCOL, PolicyServer, ServerConfig

__all__ = [
    "PROTOCOL",
    "CallableRunner",
    "ObservationError",
    "ObservationSpec",
    "PolicyCheckpointRunner",
    "PolicyRunner",
    "PolicyServer",
    "RunnerInfo",
    "ServeLimits",
    "ServerConfig",
    "validate_observation",
]
