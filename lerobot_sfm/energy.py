"""The placement legality energy ``Psi(R; D, x)`` and its four terms.

    Psi = Psi_rec + lambda_s Psi_sparse + lambda_p Psi_prim + lambda_g Psi_geo

Every term is returned per trajectory, ``(B,)``, and divided by the trajectory's number of valid
steps, so the weights carry over between timelines of different length.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from .placement import event_ends, time_to_band


@dataclass
class EnergyWeights:
    """Weights of the legality energy (defaults tuned on LASA training data).

    Attributes:
        sparse: ``lambda_s``, cost per event (the event budget).
        prim: ``lambda_p``, cost of an owner change inside a smooth stretch.
        geo: ``lambda_g``, weight of the event-geometry term.
        eta: temporal-contiguity weight inside ``c(e, e')`` (per step of gap or overlap).
        rho: exclusivity weight inside ``c(e, e')`` (per step of overlap).
        tau: smoothness scale of ``w_t = exp(-||x_{t+1} - x_t|| / tau)``, in model units.
        start: weight of step 0's reconstruction error. In a start-displacement frame (step 0 the
            start point, every later step a motion) an error there moves every position of the
            path, so set it to the timeline length there; 1 elsewhere.
    """

    sparse: float = 0.01
    prim: float = 0.01
    geo: float = 0.01
    eta: float = 0.1
    rho: float = 0.1
    tau: float = 0.1
    start: float = 1.0


def _count(valid: Tensor) -> Tensor:
    return valid.to(torch.float32).sum(-1).clamp(min=1)


def step_weights(valid: Tensor, start: float = 1.0) -> Tensor:
    """``(B, L)`` reconstruction weight of every step: 1 where valid, ``start`` at step 0, 0 outside."""
    w = valid.to(torch.float32)
    if start != 1.0:
        w = torch.cat([w[:, :1] * start, w[:, 1:]], 1)
    return w


def reconstruction(x: Tensor, x_hat: Tensor, valid: Tensor, start: float = 1.0) -> Tensor:
    """``Psi_rec = ||x - D(R)||^2`` over valid steps (step 0 weighted ``start``), ``(B,)``."""
    err = ((x - x_hat) ** 2).sum(1) * step_weights(valid, start)
    return err.sum(-1) / _count(valid)


def event_budget(events: Tensor, valid: Tensor) -> Tensor:
    """``Psi_sparse = ||R||_1``, ``(B,)``."""
    return events.sum((1, 2)) / _count(valid)  # events are >= 0; abs() would zero the gradient at 0


def primitive_integrity(gate_time: Tensor, x: Tensor, valid: Tensor, tau: float) -> Tensor:
    """``Psi_prim = sum_t w_t ||pi_{t+1} - pi_t||_1``, ``w_t = exp(-||x_{t+1} - x_t|| / tau)``, ``(B,)``.

    ``pi_t`` is the ownership over events at step ``t`` (a gate column); an owner change costs
    about 2 inside a smooth stretch and almost nothing at a kink.
    """
    step = (x[..., 1:] - x[..., :-1]).norm(dim=1)  # (B, L-1)
    w = torch.exp(-step / tau) * (valid[:, 1:] & valid[:, :-1])
    band = time_to_band(gate_time)  # (B, M, L, K): event (j, k) at its offset s
    max_len = band.shape[-1]
    change = F.pad(band, (1, 1)).diff(dim=-1).abs()  # (B, M, L, K+1): time k+s'-1 -> k+s'
    w_pad = F.pad(w, (1, max_len + 1))  # index i is the transition t = i - 1
    w_band = w_pad.unfold(-1, max_len + 1, 1)[:, : band.shape[2]]  # (B, L, K+1)
    return (change * w_band[:, None]).sum((1, 2, 3)) / _count(valid)


def geometry(
    events: Tensor, effective_atoms: Tensor, widths: Tensor, soft_masks: Tensor, eta: float, rho: float
) -> Tensor:
    """``Psi_geo = sum_{e<e'} P_e P_e' V(e, e') c(e, e')`` in factorised form, ``(B,)`` (not normalised).

    Events are ordered by onset (pairs with ``k_e < k_e'``). With ``n_k = sum_j P_{j,k}``:

    - vacancy ``V(k, k') = prod_{k<u<k'} q_u``, ``q_u = prod_j (1 - P_{j,u})``: an exclusive
      cumulative product along each row of an ``(L, L)`` matrix (exact, zeros included);
    - spatial ``sum_jj' P_jk P_j'k' ||b_j - a_j'||^2 = sb_k n_k' + n_k sa_k' - 2 (P^T b)_k . (P^T a)_k'``;
    - temporal ``sum_j P_jk |k' - k - wbar_j| * n_k'``, a table over the gap ``d = k' - k``;
    - overlap ``ovl(e, e') = sum_t m_e(t) m_e'(t)``, the intersection length of the two events'
      soft masks (exactly the integer intersection when the masks are crisp), so
      ``sum_jj' P P ovl = U U^T`` with ``U[k, t] = sum_j P_jk m_j(t - k)``.

    Cost ``O(B L (L^2 + M (C + K + L)))`` time and ``O(B L^2)`` memory, against ``(M L)^2`` literally.
    """
    b, m, length = events.shape
    max_len = soft_masks.shape[-1]
    start, end = event_ends(effective_atoms, widths)
    n = events.sum(1)  # (B, L)

    q = torch.prod(1 - events, dim=1)  # (B, L)
    u = torch.arange(length, device=events.device)
    after = u[None, :] > u[:, None]  # [k, u]: u > k
    rows = torch.where(after, q[:, None, :], torch.ones_like(q)[:, None, :])  # (B, L, L)
    vacancy = F.pad(torch.cumprod(rows, dim=-1)[..., :-1], (1, 0), value=1.0)  # exclusive: u < k'

    pb = torch.einsum("bjk,jc->bkc", events, end)
    pa = torch.einsum("bjk,jc->bkc", events, start)
    sb = torch.einsum("bjk,j->bk", events, (end**2).sum(-1))
    sa = torch.einsum("bjk,j->bk", events, (start**2).sum(-1))
    spatial = sb[:, :, None] * n[:, None, :] + n[:, :, None] * sa[:, None, :] - 2 * pb @ pa.transpose(1, 2)

    gap = (u[None, :].to(widths.dtype) - widths[:, None]).abs()  # (M, d): |d - wbar_j|
    by_gap = torch.einsum("bjk,jd->bkd", events, gap)  # (B, L, d)
    d = (u[None, :] - u[:, None]).clamp(min=0)  # [k, k'] -> k' - k
    temporal = by_gap.gather(-1, d.expand(b, length, length)) * n[:, None, :]

    cover = torch.einsum("bjk,js->bks", events, soft_masks)  # (B, L, K): U at offsets
    dense = F.pad(cover, (0, length)).reshape(b, -1)[:, : length * (length + max_len - 1)]
    dense = dense.reshape(b, length, length + max_len - 1)[..., :length]  # skew: [k, t] = cover[k, t-k]
    overlap = dense @ dense.transpose(1, 2)

    cost = spatial + eta * temporal + rho * overlap
    return (vacancy * cost * after).sum((1, 2))


def geometry_literal(
    events: Tensor, effective_atoms: Tensor, widths: Tensor, soft_masks: Tensor, eta: float, rho: float
) -> Tensor:
    """The double sum over event pairs written out, ``O((M L)^2)``: the reference for :func:`geometry`."""
    b, m, length = events.shape
    max_len = soft_masks.shape[-1]
    start, end = event_ends(effective_atoms, widths)
    spatial = ((end[:, None, :] - start[None, :, :]) ** 2).sum(-1)  # (j, j')
    total = events.new_zeros(b)
    for k in range(length):
        for k2 in range(k + 1, length):
            vacancy = torch.prod(1 - events[:, :, k + 1 : k2].reshape(b, -1), dim=1)
            temporal = (k2 - (k + widths)).abs()[:, None].expand(m, m)
            mask_k = torch.zeros(m, length + max_len, dtype=events.dtype, device=events.device)
            mask_k2 = torch.zeros_like(mask_k)
            mask_k[:, k : k + max_len] = soft_masks
            mask_k2[:, k2 : k2 + max_len] = soft_masks
            overlap = mask_k[:, :length] @ mask_k2[:, :length].T  # (j, j')
            cost = spatial + eta * temporal + rho * overlap
            pair = events[:, :, k, None] * events[:, None, :, k2]  # (B, j, j')
            total = total + vacancy * (pair * cost).sum((1, 2))
    return total


def legality_energy(
    x: Tensor,
    valid: Tensor,
    events: Tensor,
    gate_time: Tensor,
    x_hat: Tensor,
    effective_atoms: Tensor,
    widths: Tensor,
    soft_masks: Tensor,
    weights: EnergyWeights,
) -> tuple[Tensor, dict[str, Tensor]]:
    """``Psi`` per trajectory ``(B,)`` and its terms (each ``(B,)``, unweighted)."""
    terms = {
        "rec": reconstruction(x, x_hat, valid, weights.start),
        "sparse": event_budget(events, valid),
        "prim": primitive_integrity(gate_time, x, valid, weights.tau),
        "geo": geometry(events, effective_atoms, widths, soft_masks, weights.eta, weights.rho)
        / _count(valid),
    }
    total = (
        terms["rec"]
        + weights.sparse * terms["sparse"]
        + weights.prim * terms["prim"]
        + weights.geo * terms["geo"]
    )
    return total, terms
