"""``torchvision.transforms.ToTensor`` (what ``lerobot.datasets.utils`` uses to turn image features into tensors)."""

from __future__ import annotations

import numpy as np
import torch


class ToTensor:
    """PIL image / ``(H, W[, C])`` array -> ``(C, H, W)``: 8-bit data as float32 in [0, 1], other dtypes unchanged."""

    def __call__(self, pic) -> torch.Tensor:
        arr = np.asarray(pic)
        if arr.ndim == 2:
            arr = arr[:, :, None]
        t = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)
        return t.float().div(255) if arr.dtype == np.uint8 else t
