"""Image resizing shared by real cameras and imported datasets: uint8 [..., 3, H, W] to a square size."""

from __future__ import annotations

import torch


def resize_uint8(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 [..., 3, H, W] -> uint8 [..., 3, size, size]: antialiased bilinear, unchanged if already that size."""
    if tuple(images.shape[-2:]) == (size, size):
        return images.contiguous()
    lead = images.shape[:-3]
    x = images.reshape(-1, *images.shape[-3:]).float()
    y = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return y.round().clamp(0, 255).to(torch.uint8).reshape(*lead, images.shape[-3], size, size)
