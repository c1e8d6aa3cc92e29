"""``pointact.client`` is the ``pointact-client`` distribution (``packages/pointact-client``), re-exported.

The client lives in its own installable project (numpy, msgpack and websockets; no torch) so a
robot's or simulator's environment can ``pip install ./packages/pointact-client`` without pulling
pointact's pinned torch; ``pointact`` depends on it. ``pointact.client`` and its submodules
(``pointact.client.runtime``, ``.msgpack_numpy``, ``.websocket_client_policy``,
``.action_chunk_broker``, ``.async_runtime``) are the very ``pointact_client`` module objects.
"""

import sys

try:
    import pointact_client
except ImportError as err:  # pragma: no cover - only without the dependency
    raise ImportError(
        "pointact.client needs the pointact-client distribution: pip install -e packages/pointact-client "
        "(make install does it)"
    ) from err
from pointact_client import *  # noqa: F403 - the public API, re-exported
from pointact_client import __all__  # noqa: F401

for _name in pointact_client.SUBMODULES:
    sys.modules[f"{__name__}.{_name}"] = getattr(pointact_client, _name)
del _name
