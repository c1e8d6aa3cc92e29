"""Run with the python of ``.venv-openpi``: openpi's own ``WebsocketPolicyServer`` (PyPI ``openpi-server``)
hosting a plain openpi ``BasePolicy``, which knows nothing of pointact's control messages.

Usage: ``_openpi_server_script.py PORT``. The policy answers ``obs`` with ``{"actions": (H, A) float32}``,
``actions[h, a] = obs["state"][a] + 10 * h`` (H = 5, A = 3), and raises, as a real policy would, on a
frame without ``state`` (openpi's server then sends the traceback and closes the connection with 1011).
"""

import logging
import sys

import numpy as np
from openpi_client import base_policy
from openpi_server import WebsocketPolicyServer

H, A = 5, 3


class StatePolicy(base_policy.BasePolicy):
    def infer(self, obs: dict) -> dict:
        state = np.asarray(obs["state"], dtype=np.float32)
        return {"actions": state[None, :A] + 10.0 * np.arange(H, dtype=np.float32)[:, None]}


def main():
    logging.basicConfig(level=logging.INFO)
    WebsocketPolicyServer(StatePolicy(), host="127.0.0.1", port=int(sys.argv[1]),
                          metadata={"policy": "openpi-state-policy", "action_horizon": H}).serve_forever()


if __name__ == "__main__":
    main()
