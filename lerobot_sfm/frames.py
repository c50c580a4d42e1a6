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


def rotate_plane(y: Tensor, angle: Tensor) -> Tensor:
    """Rotate the first two coordinates of ``(B, C, T)`` by ``angle`` ``(B,)`` radians; others stay.

    Both frames are linear in the physical coordinates (relative to the anchor, or steps), so
    rotating in the model frame equals rotating the physical window about its anchor.
    """
    cos, sin = angle.cos()[:, None], angle.sin()[:, None]
    out = y.clone()
    out[:, 0] = cos * y[:, 0] - sin * y[:, 1]
    out[:, 1] = sin * y[:, 0] + cos * y[:, 1]
    return out


def heading_angle(observed: Tensor) -> Tensor:
    """``(B,)`` direction, in the plane of the first two coordinates, of each observed prefix's
    overall motion ``x_last - x_first`` (``(B, C, T)``; 0 for a prefix that does not move)."""
    move = observed[:, :2, -1] - observed[:, :2, 0]
    return torch.atan2(move[:, 1], move[:, 0])


def pace(observed: Tensor) -> Tensor:
    """``(B,)`` mean distance between consecutive points of each observed prefix ``(B, C, T)``."""
    return observed.diff(dim=-1).norm(dim=1).mean(-1)


def frame_scale(x: Tensor, anchor_index: int, frame: str) -> float:
    """Dataset-level scale: the RMS of the frame's raw values over ``x`` ``(N, C, T)``."""
    y, valid = to_frame(x, anchor_index, frame, 1.0)
    values = y.permute(0, 2, 1)[valid]
    return float(values.pow(2).mean().sqrt().clamp(min=1e-8))


# Whole trajectories (unconditional generation) have no observed point to anchor on. In their
# displacement frame step 0 holds the start, relative to a dataset origin, and every later step its
# per-step motion. The two get their own scales: starts spread over the workspace while steps are
# small, and under one scale the steps would be near zero in model units (the reconstruction would
# barely see them, and their errors add up along the cumulative sum).


def start_displacement_scales(x: Tensor, valid: Tensor, origin: Tensor) -> tuple[float, float]:
    """RMS of the starts around ``origin`` ``(C,)`` and of the valid per-step motions of ``x`` ``(N, C, T)``."""
    starts = x[..., 0] - origin
    steps = x.diff(dim=-1).permute(0, 2, 1)[valid[:, 1:] & valid[:, :-1]]
    return (
        float(starts.pow(2).mean().sqrt().clamp(min=1e-8)),
        float(steps.pow(2).mean().sqrt().clamp(min=1e-8)) if steps.numel() else 1.0,
    )


def to_start_displacements(x: Tensor, valid: Tensor, origin: Tensor, scales: tuple[float, float]) -> Tensor:
    """``(N, C, T)`` trajectories to ``[start - origin, x_1 - x_0, ...]`` over ``scales``; invalid steps 0."""
    y = torch.empty_like(x)
    y[..., 0] = (x[..., 0] - origin) / scales[0]
    y[..., 1:] = x.diff(dim=-1) / scales[1]
    return y * valid[:, None].to(x.dtype)


def from_start_displacements(y: Tensor, origin: Tensor, scales: tuple[float, float]) -> Tensor:
    """The inverse of :func:`to_start_displacements`: ``(..., C, T)`` back to positions."""
    start = origin[..., None] + y[..., :1] * scales[0]
    return start + torch.cat([torch.zeros_like(y[..., :1]), y[..., 1:] * scales[1]], -1).cumsum(-1)


def reverse_prefixes(x: Tensor, lengths: Tensor) -> Tensor:
    """``(N, C, T)`` with each row's first ``lengths[i]`` steps in reverse order, the rest as they are.

    Its own inverse. With it the start-displacement frame of a reversed path is a goal frame: step 0
    holds where the path ends, every later step the motion that led there, read backwards.
    """
    steps = torch.arange(x.shape[-1], device=x.device)[None]
    n = lengths.to(steps.dtype)[:, None]
    index = torch.where(steps < n, n - 1 - steps, steps)
    return x.gather(-1, index[:, None].expand_as(x))
