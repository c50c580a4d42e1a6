"""Cutting tracks into fixed-length windows, and splitting them."""

from __future__ import annotations

import torch
from torch import Tensor


def make_windows(
    tracks: list[Tensor],
    length: int,
    stride: int = 1,
    times: list[Tensor] | None = None,
    time_step: float | None = None,
) -> tuple[Tensor, Tensor]:
    """Every ``length``-step window of every track, ``(W, C, length)``, and the track of each ``(W,)``.

    Args:
        tracks: ``(C, T_i)`` arrays, one per track (an episode, a pedestrian).
        length: steps per window (observed + predicted).
        stride: step between window starts.
        times: optional ``(T_i,)`` frame ids; with ``time_step``, a window is kept only when its
            frames are contiguous (every difference equals ``time_step``).
    """
    out, owner = [], []
    for i, track in enumerate(tracks):
        if track.shape[-1] < length:
            continue
        w = track.unfold(-1, length, stride).permute(1, 0, 2)  # (n, C, length)
        if times is not None and time_step is not None:
            tw = times[i].unfold(-1, length, stride)
            w = w[((tw.diff(dim=-1) - time_step).abs() < 1e-6 * max(abs(time_step), 1)).all(-1)]
        out.append(w)
        owner.append(torch.full((len(w),), i, dtype=torch.long))
    if not out:
        raise ValueError(f"no track has {length} steps: lower the window length or check the data")
    return torch.cat(out), torch.cat(owner)


def split_tracks(num_tracks: int, fractions: tuple[float, ...], seed: int = 0) -> list[Tensor]:
    """Random split of track indices by the given fractions (by episode, so no window leaks)."""
    perm = torch.randperm(num_tracks, generator=torch.Generator().manual_seed(seed))
    bounds = torch.tensor([0.0, *torch.tensor(fractions).cumsum(0).tolist()]) * num_tracks
    bounds = bounds.round().long().tolist()
    bounds[-1] = num_tracks
    return [perm[bounds[i] : bounds[i + 1]] for i in range(len(fractions))]
