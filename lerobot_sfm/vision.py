"""Image features for the context: a torchvision ResNet trunk, pooled, projected."""

from __future__ import annotations

import torchvision
from torch import Tensor, nn


class ImageEncoder(nn.Module):
    """``(B, 3, H, W)`` images to ``(B, out_dim)`` features.

    A torchvision ResNet without its classifier, global average pooling, then a linear map. Random
    init by default; ``weights`` takes a torchvision weight name (``"ResNet18_Weights.IMAGENET1K_V1"``),
    which needs the weights in the torch cache or a network.
    """

    def __init__(self, backbone: str = "resnet18", weights: str | None = None, out_dim: int = 64) -> None:
        super().__init__()
        if not backbone.startswith("resnet") or not hasattr(torchvision.models, backbone):
            raise ValueError(f"backbone must name a torchvision ResNet (e.g. 'resnet18'), got {backbone!r}")
        net = getattr(torchvision.models, backbone)(weights=weights)
        self.trunk = nn.Sequential(*list(net.children())[:-1])  # everything up to and with the avg pool
        self.proj = nn.Linear(net.fc.in_features, out_dim)
        self.out_dim = out_dim

    def forward(self, images: Tensor) -> Tensor:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
        return self.proj(self.trunk(images).flatten(1))
