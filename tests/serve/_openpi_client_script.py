"""Run with the python of ``.venv-openpi`` (numpy < 2 + the PyPI ``openpi-client``, no pointact, no torch).

Usage: ``_openpi_client_script.py PORT OBS.npz INSTRUCTION``: connects with
``openpi_client.websocket_client_policy.WebsocketClientPolicy``, sends the observation of ``OBS.npz`` (keys
``images/<cam>``, ``depths/<cam>``, ``K_cam/<cam>``, ``T_world_cam/<cam>``, ``state``), then the same
observation with a wrong-sized state on a new connection, and prints one JSON line: numpy version,
server metadata, the actions and the error text of the malformed request.
"""

import json
import sys

import numpy as np
from openpi_client import websocket_client_policy


def main():
    port, obs_path, instruction = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    obs = {"instruction": instruction}
    with np.load(obs_path, allow_pickle=False) as data:
        for key in data.files:
            if "/" in key:
                group, cam = key.split("/", 1)
                obs.setdefault(group, {})[cam] = data[key]
            else:
                obs[key] = data[key]
    client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
    meta = client.get_server_metadata()
    reply = client.infer(obs)
    bad = dict(obs, state=np.zeros(obs["state"].shape[0] + 2, np.float32))
    error = None
    try:
        websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port).infer(bad)
    except RuntimeError as exc:
        error = str(exc)
    print(json.dumps({
        "numpy": np.__version__,
        "metadata": meta,
        "actions": np.asarray(reply["actions"]).tolist(),
        "actions_dtype": str(np.asarray(reply["actions"]).dtype),
        "error": error,
    }, default=str))


if __name__ == "__main__":
    main()
