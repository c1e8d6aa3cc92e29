"""pointact: train, evaluate and serve 3D-aware Vision-Language-Action policies.

Rooms (imports point left only):
``geometry -> ptv3 -> vlm -> policy -> data -> envs -> train -> serve / eval -> cli``.
Heavy optional dependencies (simulators, zarr, websockets, accelerate) load inside their room,
never at ``import pointact``.
"""

__version__ = "0.1.0"
