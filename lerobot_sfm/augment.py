"""Mirror augmentation: a reflection of 2-D point features about a line, as one affine map.

A task whose scene is symmetric about a line (PushT's goal T and square workspace about the T's
axis) has, for every demonstration, a mirrored one that is just as valid. Features that are flat
lists of 2-D points ``[x0, y0, x1, y1, ...]`` (an agent position, a target position, the keypoints
of an object) mirror by reflecting every point; keypoints that name parts of a symmetric object
also swap (the left corner's reflection is where the right corner now is), which ``order`` says.

The map is affine in raw units and stays affine after per-dimension normalization, so a policy
that only sees normalized batches applies :func:`in_normalized_units` of it: one matmul per feature.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def reflection_affine(
    line: Sequence[float], num_points: int, order: Sequence[int] | None = None
) -> tuple[Tensor, Tensor]:
    """``(A, b)``, ``(2P, 2P)`` and ``(2P,)``: ``A @ x + b`` reflects every point of the flat points ``x``
    about ``line`` = ``(px, py, dx, dy)`` (the line through ``(px, py)`` along ``(dx, dy)``), and puts
    the reflection of point ``order[k]`` in slot ``k`` (``order`` None: each point stays in its slot)."""
    if len(line) != 4:
        raise ValueError(f"a mirror line is (px, py, dx, dy), got {list(line)}")
    px, py, dx, dy = (float(v) for v in line)
    norm = (dx * dx + dy * dy) ** 0.5
    if norm == 0:
        raise ValueError(f"the mirror line's direction (dx, dy) must not be zero, got {list(line)}")
    order = list(range(num_points)) if order is None else [int(k) for k in order]
    if sorted(order) != list(range(num_points)):
        raise ValueError(f"order must be a permutation of 0..{num_points - 1}, got {order}")
    d = torch.tensor([dx / norm, dy / norm], dtype=torch.float64)
    flip = 2 * torch.outer(d, d) - torch.eye(2, dtype=torch.float64)  # reflection about the direction
    point = torch.tensor([px, py], dtype=torch.float64)
    matrix = torch.zeros(2 * num_points, 2 * num_points, dtype=torch.float64)
    for slot, source in enumerate(order):
        matrix[2 * slot : 2 * slot + 2, 2 * source : 2 * source + 2] = flip
    offset = (point - flip @ point).repeat(num_points)  # p -> c + F (p - c)
    return matrix.float(), offset.float()


def in_normalized_units(
    matrix: Tensor, offset: Tensor, scale: Tensor, shift: Tensor
) -> tuple[Tensor, Tensor]:
    """The affine map ``(matrix, offset)`` for normalized values ``u``, where raw ``= scale * u + shift``
    per dimension: ``u' = (matrix (scale u + shift) + offset - shift) / scale``."""
    return matrix * scale[None, :] / scale[:, None], (matrix @ shift + offset - shift) / scale


def mirror_rows(x: Tensor, matrix: Tensor, offset: Tensor, rows: Tensor) -> Tensor:
    """``x`` ``(B, ..., D)`` with the affine map applied along its last axis in the rows where ``rows``
    ``(B,)`` is True, the other rows as they were."""
    mirrored = x @ matrix.T.to(x) + offset.to(x)
    return torch.where(rows.view(-1, *([1] * (x.dim() - 1))), mirrored, x)


SYMMETRIES = ("mirror", "reverse")


def with_symmetries(windows: Tensor, symmetries: Sequence[str]) -> Tensor:
    """``windows`` ``(N, C >= 2, T)`` and their images under ``symmetries`` (a subset of
    :data:`SYMMETRIES`), ``N * 2 ** len(set(symmetries))`` windows, the originals first.

    Where the data have no preferred side or direction of time, every window's images are as valid
    as the window: ``"mirror"`` negates the second coordinate (the path reflected about the first
    axis; a frame that turns each window to its own heading then sees it reflected about that
    heading), and ``"reverse"`` plays the window backwards (its last steps become the observed
    prefix of a walk the other way). Both together also give the mirrored reversals.
    """
    unknown = [s for s in symmetries if s not in SYMMETRIES]
    if unknown:
        raise ValueError(f"unknown symmetries {unknown}: choose from {list(SYMMETRIES)}")
    if windows.dim() != 3 or windows.shape[1] < 2:
        raise ValueError(f"windows must be (N, C >= 2, T), got {tuple(windows.shape)}")
    out = [windows]
    if "reverse" in symmetries:
        out.append(windows.flip(-1))
    if "mirror" in symmetries:
        sign = torch.ones(windows.shape[1], 1, dtype=windows.dtype)
        sign[1] = -1
        out += [w * sign for w in out]
    return torch.cat(out)
