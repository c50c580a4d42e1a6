"""Points in the frame of a rigid object seen through its keypoints.

Pushing is about where the pusher is against the object's sides: "behind the T's stem" is one
place in the T's own frame, but a different world position for every pose the T is in. A policy
that only sees world coordinates must learn the rotation that relates them (a product of the
pusher's offset and the object's angle) from data; handing it the pusher's position in the object's
frame saves it that. The frame is rigidly attached to the keypoints, so any two distinct keypoints
define it: origin at their mean, x axis from keypoint ``axis[0]`` to keypoint ``axis[1]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def in_object_frame(points: Tensor, keypoints: Tensor, axis: Sequence[int]) -> Tensor:
    """``(..., 2)`` ``points`` expressed in the frame of the object whose ``(..., P, 2)`` ``keypoints``
    are given (same units): translated to the keypoints' mean, turned so that the direction from
    keypoint ``axis[0]`` to keypoint ``axis[1]`` is +x. Invariant to moving and turning the scene."""
    first, second = (int(k) for k in axis)
    origin = keypoints.mean(dim=-2)
    direction = keypoints[..., second, :] - keypoints[..., first, :]
    unit = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    offset = points - origin
    along = (offset * unit).sum(dim=-1)
    across = unit[..., 0] * offset[..., 1] - unit[..., 1] * offset[..., 0]
    return torch.stack([along, across], dim=-1)
