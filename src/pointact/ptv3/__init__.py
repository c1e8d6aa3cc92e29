"""Pure-PyTorch Point Transformer V3 (Sonata/Concerto v3m2): point batch, encoder/decoder, checkpoint loader.

Quick start::

    from pointact.ptv3 import PTv3Config, PointTransformerV3, Point
    model = PointTransformerV3(PTv3Config.small(in_channels=6)).eval()
    point = Point.from_batch(coord, feat, offset, grid_size=0.02)   # (N,3) m, (N,6), (B,) int64
    out = model(point)                                               # out.feat (N, 64)

``PTv3Config`` (``pointact.ptv3.config``) is torch-free; the model parts import torch on first use
(attribute access on this package), so configuration code can import the config without torch.
"""

from __future__ import annotations

from pointact.registry import lazy_exports

from .config import VALID_ORDERS, PTv3Config

# name -> submodule holding it (imported on first access: they need torch)
_LAZY = {
    **dict.fromkeys(("CheckpointMismatchError", "load_pretrained", "load_state_dict", "save_pretrained"), "checkpoint"),
    **dict.fromkeys(("BlockFactory", "PointTransformerV3", "StageOutput"), "model"),
    **dict.fromkeys(("MLP", "Block", "DropPath", "Embedding", "GridPooling", "GridUnpooling", "SerializedAttention",
                     "patch_attention"), "modules"),
    **dict.fromkeys(("encode", "hilbert_encode", "serialize", "z_order_encode"), "serialization"),
    **dict.fromkeys(("SubMConv3d", "submconv3d"), "sparse_conv"),
    **dict.fromkeys(("PatchLayout", "Point", "batch_to_offset", "compute_grid_coord", "grid_sample", "neighbor_table",
                     "offset_to_batch", "patch_partition", "QueryTrim"), "structure"),
}


__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "MLP",
    "VALID_ORDERS",
    "Block",
    "BlockFactory",
    "CheckpointMismatchError",
    "DropPath",
    "Embedding",
    "GridPooling",
    "GridUnpooling",
    "PTv3Config",
    "PatchLayout",
    "Point",
    "PointTransformerV3",
    "QueryTrim",
    "SerializedAttention",
    "StageOutput",
    "SubMConv3d",
    "batch_to_offset",
    "compute_grid_coord",
    "encode",
    "grid_sample",
    "hilbert_encode",
    "load_pretrained",
    "load_state_dict",
    "neighbor_table",
    "offset_to_batch",
    "patch_attention",
    "patch_partition",
    "save_pretrained",
    "serialize",
    "submconv3d",
    "z_order_encode",
]
