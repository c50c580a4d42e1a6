"""Coordinate frames the dictionary composes in.

- ``position``: coordinates relative to an anchor step (the last observed point), divided by a
  dataset-level scale. Atoms are pieces of path.
- ``displacement``: per-step velocities ``(x_t - x_{t-1}) / scale``; the path is their cumulative
  sum from the anchor. Atoms are translation-invariant pieces of motion. Step 0 has no
  predecessor inside the window, so it is marked invalid.
"""

from __future__ import annotations

import torch
from torch import Tensor

FRAMES = ("position", "displacement")


def check_frame(frame: str) -> None:
    if frame not in FRAMES:
        raise ValueError(f"unknown frame {frame!r}: use one of {FRAMES}")


def to_frame(x: Tensor, anchor_index: int, frame: str, scale: float) -> tuple[Tensor, Tensor]:
    """``(B, C, T)`` physical trajectories to the model frame, and the ``(B, T)`` validity it implies."""
    check_frame(frame)
    valid = torch.ones(x.shape[0], x.shape[-1], dtype=torch.bool, device=x.device)
    if frame == "position":
        return (x - x[..., anchor_index : anchor_index + 1]) / scale, valid
    y = torch.zeros_like(x)
    y[..., 1:] = x.diff(dim=-1) / scale
    valid[:, 0] = False
    return y, valid


def from_frame(y: Tensor, anchor: Tensor, anchor_index: int, frame: str, scale: float) -> Tensor:
    """Model-frame ``(..., C, T)`` back to physical coordinates, given the anchor point ``(..., C)``."""
    check_frame(frame)
    if frame == "position":
        return y * scale + anchor[..., None]
    steps = y * scale
    forward = steps.cumsum(-1)  # sum_{u<=t} y_u
    # x_t = x_a + sum_{a < u <= t} y_u  (also right for t < a, where the sum is negative)
    return anchor[..., None] + forward - forward[..., anchor_index : anchor_index + 1]


def frame_scale(x: Tensor, anchor_index: int, frame: str) -> float:
    """Dataset-level scale: the RMS of the frame's raw values over ``x`` ``(N, C, T)``."""
    y, valid = to_frame(x, anchor_index, frame, 1.0)
    values = y.permute(0, 2, 1)[valid]
    return float(values.pow(2).mean().sqrt().clamp(min=1e-8))
