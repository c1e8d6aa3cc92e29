"""Pure-PyTorch Point Transformer V3 (Sonata/Concerto v3m2): point batch, encoder/decoder, checkpoint loader.

Quick start::

    from pointact.ptv3 import PTv3Config, PointTransformerV3, Point
    model = PointTransformerV3(PTv3Config.small(in_channels=6)).eval()
    point = Point.from_batch(coord, feat, offset, grid_size=0.02)   # (N,3) m, (N,6), (B,) int64
    out = model(point)                                               # out.feat (N, 64)
"""

from .checkpoint import CheckpointMismatchError, load_pretrained, load_state_dict, save_pretrained
from .config import VALID_ORDERS, PTv3Config
from .model import BlockFactory, PointTransformerV3, StageOutput
from .modules import (
    MLP,
    Block,
    DropPath,
    Embedding,
    GridPooling,
    GridUnpooling,
    SerializedAttention,
    patch_attention,
)
from .serialization import encode, hilbert_encode, serialize, z_order_encode
from .sparse_conv import SubMConv3d, submconv3d
from .structure import (
    PatchLayout,
    Point,
    batch_to_offset,
    compute_grid_coord,
    grid_sample,
    neighbor_table,
    offset_to_batch,
    patch_partition,
)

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
