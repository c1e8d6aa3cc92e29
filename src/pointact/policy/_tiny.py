"""Tiny PTv3 layouts for tests and the CPU demo (a few hundred thousand parameters)."""

from __future__ import annotations


def tiny_ptv3_config(in_channels: int = 6, patch_size: int = 16):
    """3-stage U-Net, widths (16, 32, 64), decoder (16, 32), windows of ``patch_size`` points."""
    from pointact.ptv3.config import PTv3Config

    return PTv3Config(
        in_channels=in_channels,
        stride=(2, 2),
        enc_depths=(1, 1, 2),
        enc_channels=(16, 32, 64),
        enc_num_head=(2, 2, 4),
        enc_patch_size=(patch_size,) * 3,
        dec_depths=(1, 1),
        dec_channels=(16, 32),
        dec_num_head=(2, 2),
        dec_patch_size=(patch_size,) * 2,
        enc_mode=False,
    )
