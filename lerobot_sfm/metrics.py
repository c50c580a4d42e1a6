"""Forecasting and generation metrics.

Trajectories are ``(..., C, T)`` arrays in physical units. Best-of-K follows LED and MoFlow: the
minimum over the K samples is taken separately for ADE and for FDE.
"""

from __future__ import annotations

import torch
from torch import Tensor


def displacement_errors(pred: Tensor, truth: Tensor) -> Tensor:
    """``(..., T)`` L2 error per predicted step; ``pred`` and ``truth`` are ``(..., C, T)``."""
    if pred.shape[-2:] != truth.shape[-2:]:
        raise ValueError(f"prediction {tuple(pred.shape)} and truth {tuple(truth.shape)} differ in (C, T)")
    return (pred - truth).norm(dim=-2)


def ade(pred: Tensor, truth: Tensor) -> Tensor:
    """Average displacement error per trajectory, ``(...,)``."""
    return displacement_errors(pred, truth).mean(-1)


def fde(pred: Tensor, truth: Tensor) -> Tensor:
    """Final displacement error per trajectory, ``(...,)``."""
    return displacement_errors(pred, truth)[..., -1]


def min_ade(samples: Tensor, truth: Tensor) -> Tensor:
    """minADE_K: ``samples`` ``(B, K, C, T)``, ``truth`` ``(B, C, T)``, result ``(B,)``."""
    return ade(samples, truth[:, None]).amin(1)


def min_fde(samples: Tensor, truth: Tensor) -> Tensor:
    """minFDE_K, the minimum taken independently of minADE's, ``(B,)``."""
    return fde(samples, truth[:, None]).amin(1)


def repeated_samples(samples: Tensor, tol: float = 1e-4) -> Tensor:
    """``(B, K)``: whether each of a row's samples ``(B, K, C, T)`` repeats an earlier one of the row,
    two samples being the same when no step of one is farther than ``tol`` (physical units) from the
    other's."""
    gap = (samples[:, :, None] - samples[:, None]).norm(dim=-2).amax(-1)  # (B, K, K) worst step apart
    earlier = torch.ones(gap.shape[1:], dtype=torch.bool, device=gap.device).tril(-1)
    return ((gap <= tol) & earlier).any(-1)


def distinct_samples(samples: Tensor, tol: float = 1e-4) -> Tensor:
    """How many of each row's K samples differ from every earlier one, ``(B, K, C, T)`` to ``(B,)``.

    Best-of-K spends a guess on every repeat, so fewer than K distinct samples is a forecast set
    smaller than it looks (a discrete generator can draw one composition twice).
    """
    return (~repeated_samples(samples, tol)).sum(1)


def endpoint_spread(samples: Tensor) -> Tensor:
    """Mean distance of each row's K final positions from their centroid, ``(B, K, C, T)`` to ``(B,)``:
    how widely a best-of-K set fans out at the horizon (0 when every sample ends at one point), in
    the samples' units."""
    end = samples[..., -1]
    return (end - end.mean(1, keepdim=True)).norm(dim=-1).mean(1)


def fde_ade_ratio(fde_value: float, ade_value: float) -> float:
    """FDE/ADE: near 1 when error does not pile up along the horizon, larger when it does."""
    return float(fde_value) / max(float(ade_value), 1e-12)


def occupancy_histogram(trajectories: Tensor, valid: Tensor, edges: list[Tensor]) -> Tensor:
    """Joint histogram of positions and per-step speed, normalised to sum to 1.

    The JSD histogram of this project: every valid step of every trajectory contributes one count
    to a ``bins^C x bins`` grid over (position coordinates..., speed), where speed is the step
    length ``||x_t - x_{t-1}||`` (the first step of a trajectory takes the second's speed). The bin
    edges are fixed from the real data (``histogram_edges``) and shared by every method compared.

    Args:
        trajectories: ``(N, C, T)``.
        valid: ``(N, T)`` booleans.
        edges: ``C + 1`` tensors of bin edges (positions, then speed).
    """
    steps = trajectories.diff(dim=-1).norm(dim=1)
    speed = torch.cat([steps[:, :1], steps], dim=1)
    values = torch.cat([trajectories, speed[:, None]], dim=1).permute(0, 2, 1)[valid.bool()]  # (P, C+1)
    index = torch.zeros(len(values), dtype=torch.long)
    size = 1
    for d, e in enumerate(edges):
        bins = len(e) - 1
        i = (torch.bucketize(values[:, d].contiguous(), e[1:-1].contiguous())).clamp(0, bins - 1)
        index = index * bins + i
        size *= bins
    hist = torch.bincount(index, minlength=size).to(torch.float64)
    return hist / hist.sum().clamp(min=1)


def histogram_edges(trajectories: Tensor, valid: Tensor, bins: int = 16) -> list[Tensor]:
    """Equal-width bin edges over the range of the real data, one set per coordinate and speed."""
    steps = trajectories.diff(dim=-1).norm(dim=1)
    speed = torch.cat([steps[:, :1], steps], dim=1)
    values = torch.cat([trajectories, speed[:, None]], dim=1).permute(0, 2, 1)[valid.bool()]
    lo, hi = values.amin(0), values.amax(0)
    return [torch.linspace(float(lo[d]), float(hi[d]) + 1e-9, bins + 1) for d in range(values.shape[1])]


def jsd(p: Tensor, q: Tensor) -> float:
    """Jensen-Shannon divergence (natural log, so in ``[0, ln 2]``) between two histograms."""
    p, q = p / p.sum(), q / q.sum()
    m = 0.5 * (p + q)

    def kl(a: Tensor, b: Tensor) -> Tensor:
        nz = a > 0
        return (a[nz] * (a[nz] / b[nz]).log()).sum()

    return float(0.5 * kl(p, m) + 0.5 * kl(q, m))
