"""Placements: binary onsets, the winner-take-all gate and synthesis ``D(R)``.

A placement ``R`` is an ``(B, M, L)`` array: ``R[b, j, k] = 1`` means atom ``j`` starts at step ``k``
of trajectory ``b``. An event ``(j, k)`` covers steps ``k .. k + wbar_j - 1``. Per-event quantities
live in two layouts:

- *band* ``(B, M, L, K)``: ``[j, k, s]`` is event ``(j, k)`` at its own offset ``s`` (time ``k + s``);
- *time* ``(B, M, K, L)``: ``[j, s, t]`` is event ``(j, t - s)`` at time ``t`` (see :func:`time_to_band`).

Synthesis is one contraction in the time layout:
``x_hat[:, t] = sum_{j, s} G[j, s, t] * dt_j[:, s]``, with ``G`` the gate. The gate is hard in the
forward pass (one owner per step: the covering event with the latest onset, ties to the lower atom
index) and straight-through backward (a soft ownership over covering events weighted by their
placement value), so wherever event ``(j, k)`` owns step ``t``, ``x_hat[:, t] == dt_j[:, t - k]``
exactly, and steps no event covers are zero. Before synthesis, :func:`one_per_onset` keeps one
event per onset (the most probable), since two atoms starting at one step cannot both own it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

SEQUENCE_GRADIENTS = ("slots", "chain")


def straight_through_bernoulli(logits: Tensor, sample: bool = True, generator=None) -> Tensor:
    """Binary onsets from logits with the straight-through estimator.

    ``b ~ Bernoulli(sigmoid(l))``, ``r = b + q - stopgrad(q)``: the forward value is binary, the
    gradient is that of ``q = sigmoid(l)``. With ``sample=False`` the onsets are ``q > 0.5``.
    """
    q = torch.sigmoid(logits)
    if sample:
        b = (torch.rand(q.shape, generator=generator, device=q.device, dtype=q.dtype) < q).to(q.dtype)
    else:
        b = (q > 0.5).to(q.dtype)
    return b + (q - q.detach())  # parenthesised: exactly b in the forward pass


def with_no_onset(logits: Tensor) -> Tensor:
    """``(B, M, L)`` onset logits to ``(B, M + 1, L)``: the ``M`` atoms, then "no onset" at logit 0."""
    return torch.cat([logits, torch.zeros_like(logits[:, :1])], 1)


def straight_through_categorical(logits: Tensor, sample: bool = True, generator=None) -> Tensor:
    """At most one onset per step: one draw per step among "atom ``j`` starts here" (logit ``l_j``)
    and "no onset" (logit 0), with the straight-through estimator.

    ``c ~ Categorical(softmax([l, 0]))``, ``r = onehot(c) + p - stopgrad(p)`` with ``p`` the atom rows
    of that softmax. Against :func:`straight_through_bernoulli` (a coin per atom, of which
    :func:`one_per_onset` keeps the most probable), an atom's gradient here moves probability away
    from the other atoms at its step: it says "start this atom instead", not "start one more".
    ``sample=False`` takes the most probable choice: an event exactly where the largest logit is
    above 0, the same events as the Bernoulli's ``q > 0.5`` after :func:`one_per_onset`.
    """
    full = with_no_onset(logits).softmax(1)  # (B, M + 1, L)
    if sample:
        u = torch.rand(full[:, :1].shape, generator=generator, device=full.device, dtype=full.dtype)
        choice = (full.detach().cumsum(1) < u).sum(1, keepdim=True).clamp(max=full.shape[1] - 1)
    else:
        choice = full.detach().argmax(1, keepdim=True)
    hard = torch.zeros_like(full).scatter_(1, choice, 1.0)[:, :-1]
    p = full[:, :-1]
    return hard + (p - p.detach())


def binarize(placement: Tensor) -> Tensor:
    """Events of a real-valued placement: forward ``R > 0.5``, backward through ``clamp(R, 0, 1)``.

    A binary straight-through placement passes unchanged, so one function serves the dictionary
    side (``R_dec``) and the flow side (``R_flow``).
    """
    soft = placement.clamp(0, 1)
    return (placement.detach() > 0.5).to(placement.dtype) + (soft - soft.detach())


def one_per_onset(events: Tensor, priority: Tensor) -> Tensor:
    """Keep, at every onset, only the event of highest ``priority`` among those that fired.

    Two atoms starting at the same step cannot both own it, so the weaker ones are dropped before
    synthesis (their entries become exact zeros); the winner and the events that did not fire keep
    their straight-through gradients.
    ``priority`` ``(B, M, L)`` is the placement probability ``q`` (dictionary side) or the flow's
    continuous endpoint (flow side).
    """
    fired = events.detach() > 0.5
    score = torch.where(fired, priority.detach(), torch.full_like(priority, -torch.inf))
    best = score.argmax(dim=1, keepdim=True)
    # Events that did not fire stay (value 0, gradient intact: the "switch on" signal).
    drop = fired & ~torch.zeros_like(fired).scatter_(1, best, True)
    return events * (~drop).to(events.dtype)


def _offset_index(length: int, max_len: int, device) -> tuple[Tensor, Tensor]:
    """``(K, L)`` index ``t - s`` for the time layout and whether it is a real onset (``>= 0``)."""
    s = torch.arange(max_len, device=device)[:, None]
    t = torch.arange(length, device=device)[None, :]
    return (t - s).clamp(min=0), t - s >= 0


def time_to_band(timeline: Tensor) -> Tensor:
    """``(..., K, L)`` time layout to ``(..., L, K)`` band ``[k, s] = timeline[s, k + s]``."""
    max_len, length = timeline.shape[-2], timeline.shape[-1]
    s = torch.arange(max_len, device=timeline.device)[:, None]
    k = torch.arange(length, device=timeline.device)[None, :]
    idx, ok = (k + s).clamp(max=length - 1), k + s < length
    gathered = timeline.gather(-1, idx.expand(*timeline.shape[:-2], max_len, length))
    return (gathered * ok.to(timeline.dtype)).transpose(-1, -2)


def gate(events: Tensor, widths: Tensor, soft_masks: Tensor, null_weight: float = 0.25) -> Tensor:
    """The per-event winner-take-all gate, ``(B, M, K, L)`` in the time layout.

    Args:
        events: ``(B, M, L)`` binary straight-through placement (see :func:`binarize`).
        widths: ``(M,)`` integer lengths ``wbar_j`` (straight-through values are fine).
        soft_masks: ``(M, K)`` soft length masks, used by the backward surrogate.
        null_weight: weight of "no owner" in the soft ownership; bounds its gradient by ``1/null``.

    Forward: at every step, the covering event with the latest onset (ties: lower atom index)
    owns it. Backward: ``soft[e, t] = R_e m_e(t - k_e) / (null + sum_e' R_e' m_e'(t - k_e'))``.
    """
    b, m, length = events.shape
    max_len = soft_masks.shape[-1]
    idx, ok = _offset_index(length, max_len, events.device)
    on_time = events.detach()[:, :, idx] > 0.5  # (B, M, K, L): event (j, t-s) is on
    within = torch.arange(max_len, device=events.device)[None, :] < widths.detach().round()[:, None]
    cover = on_time & ok & within[None, :, :, None]
    # First covering event in (s, j) order = latest onset, then lowest atom index.
    flat = cover.permute(0, 2, 1, 3).reshape(b, max_len * m, length)
    winner = flat.to(torch.uint8).argmax(dim=1, keepdim=True)
    hard = torch.zeros_like(flat, dtype=events.dtype).scatter_(1, winner, 1.0)
    hard = hard * flat.any(dim=1, keepdim=True).to(events.dtype)
    hard = hard.reshape(b, max_len, m, length).permute(0, 2, 1, 3)
    if not (torch.is_grad_enabled() and (events.requires_grad or soft_masks.requires_grad)):
        return hard  # the surrogate below only carries gradients: its forward value is exactly 0

    weight = events[:, :, idx] * ok.to(events.dtype) * soft_masks[None, :, :, None]
    soft = weight / (null_weight + weight.sum(dim=(1, 2), keepdim=True))
    return hard + (soft - soft.detach())


def synthesize(gate_time: Tensor, effective_atoms: Tensor) -> Tensor:
    """``D(R)``: ``(B, C, L)`` trajectory from a time-layout gate and ``(M, C, K)`` effective atoms."""
    return torch.einsum("bjst,jcs->bct", gate_time, effective_atoms)


@dataclass(frozen=True)
class Event:
    """One primitive in a trajectory: ``atom`` starts at ``onset``, runs ``length`` steps, owns
    ``owned`` of them (the rest are taken by a later event)."""

    atom: int
    onset: int
    length: int
    owned: int


def decompose(gate_time: Tensor, widths: Tensor) -> list[list[Event]]:
    """The events that own at least one step of each trajectory, in onset order.

    Args:
        gate_time: ``(B, M, K, L)`` gate (its forward values are read).
        widths: ``(M,)`` integer lengths.
    """
    owned = time_to_band(gate_time.detach()).sum(-1)  # (B, M, L): steps each event owns
    out = []
    for row in owned:
        atoms, onsets = torch.nonzero(row > 0.5, as_tuple=True)
        order = torch.argsort(onsets * row.shape[0] + atoms)
        out.append(
            [
                Event(
                    int(atoms[i]),
                    int(onsets[i]),
                    int(widths[atoms[i]].round()),
                    int(row[atoms[i], onsets[i]]),
                )
                for i in order
            ]
        )
    return out


def event_costs(x: Tensor, valid: Tensor, effective_atoms: Tensor, masks: Tensor, mean: bool) -> Tensor:
    """``(B, M, L)`` matching cost of atom ``j`` starting at step ``k``: ``||x[k+s] - dt_j[s]||^2``
    over the atom's steps ``s`` (weighted by ``masks`` ``(M, K)``) that fall on valid steps; summed,
    or with ``mean`` averaged over those steps."""
    max_len = effective_atoms.shape[-1]
    xw = F.pad(x, (0, max_len - 1)).unfold(-1, max_len, 1)  # (B, C, L, K)
    vw = F.pad(valid.to(x.dtype), (0, max_len - 1)).unfold(-1, max_len, 1)  # (B, L, K)
    mw = masks[None, :, None, :] * vw[:, None]  # (B, M, L, K)
    cost = (
        torch.einsum("bjks,bcks->bjk", mw, xw**2)
        - 2 * torch.einsum("bjks,bcks,jcs->bjk", mw, xw, effective_atoms)
        + torch.einsum("bjks,jcs->bjk", mw, effective_atoms**2)
    )
    return cost / mw.sum(-1).clamp(min=1e-3) if mean else cost


@torch.no_grad()
def best_chain(cost: Tensor, valid: Tensor, widths: Tensor, transition: Tensor | None = None) -> Tensor:
    """The legal placement of least total cost: binary onsets ``(B, M, L)``.

    A legal placement here is a chain of events, each starting where the previous one ends, that
    covers the valid steps from step 0 with no gap and no overlap (the last event may run past the
    end). Dynamic programming over (time, last atom) finds, exactly, the chain of least
    ``sum_e cost[j_e, k_e] + sum_(e, e' consecutive) transition[j_e, j_e']``, in ``O(B M^2 L)``.

    Args:
        cost: ``(B, M, L)`` price of event ``(j, k)``.
        valid: ``(B, L)`` booleans, a prefix of each row (onsets only there).
        widths: ``(M,)`` integer lengths (rounded here).
        transition: ``(M, M)`` price of atom ``j'`` right after atom ``j`` (default 0).
    """
    b, m, length = cost.shape
    w = widths.detach().round().long().clamp(min=1)
    max_len = int(w.max())
    n = valid.sum(-1)  # (B,)
    horizon = length + max_len
    trans = cost.new_zeros(m, m) if transition is None else transition.detach().to(cost)
    # best[:, t, j]: least cost of a chain that covers steps 0..t-1 and ends with atom j
    best = torch.full((b, horizon, m), torch.inf, device=cost.device, dtype=cost.dtype)
    previous = torch.zeros(b, horizon, m, dtype=torch.long, device=cost.device)
    rows, atoms = torch.arange(b, device=cost.device), torch.arange(m, device=cost.device)
    for t in range(1, horizon):
        k = t - w  # (M,): where each atom would have to start to end at t
        ok = (k >= 0)[None] & (k[None] < n[:, None])  # onsets only on valid steps
        before = best[:, k.clamp(min=0)] + trans.T[None]  # (B, j, j'): chain to k ending in j', then j
        before, previous[:, t] = before.min(-1)
        before = torch.where(k[None] == 0, 0.0, before)  # the first event follows nothing
        total = before + cost[:, atoms, k.clamp(0, length - 1)]
        best[:, t] = torch.where(ok, total, torch.inf)
    # end anywhere from the last valid step to max_len - 1 steps past it, with any atom
    ends = n[:, None] + torch.arange(max_len, device=cost.device)[None]  # (B, max_len)
    flat = best.gather(1, ends[..., None].expand(-1, -1, m)).reshape(b, -1).argmin(-1)
    t, j = ends[rows, flat // m], flat % m
    events = torch.zeros_like(cost)
    while bool((t > 0).any()):
        live = t > 0
        k = (t - w[j]).clamp(min=0)
        events[rows[live], j[live], k[live]] = 1.0
        j = torch.where(live, previous[rows, t, j], j)
        t = torch.where(live, k, t)
    return events


def chain_transitions(events: Tensor) -> Tensor:
    """``(M, M)`` counts of atom ``j'`` as the next event after atom ``j`` (by onset) over the binary
    placements ``events`` ``(B, M, L)``: the chains' bigram statistics."""
    m = events.shape[1]
    counts = torch.zeros(m * m, dtype=torch.long, device=events.device)
    for row in events:
        atoms, onsets = torch.nonzero(row > 0.5, as_tuple=True)
        chain = atoms[torch.argsort(onsets)]
        counts += torch.bincount(chain[:-1] * m + chain[1:], minlength=m * m)
    return counts.view(m, m).to(events.dtype)


def chain_sequence(events: Tensor, slots: int) -> Tensor:
    """The atoms of chains ``events`` ``(B, M, L)`` in onset order, ``(B, slots)`` long ids, padded
    with ``M`` (no atom) after the last event: a chain written as the sequence of its atoms, which
    with the atoms' widths says where every event starts (:func:`sequence_chain`)."""
    b, m, _ = events.shape
    ids = torch.full((b, slots), m, dtype=torch.long, device=events.device)
    for i, row in enumerate(events):
        atoms, onsets = torch.nonzero(row > 0.5, as_tuple=True)
        if len(atoms) > slots:
            raise ValueError(
                f"chain {i} has {len(atoms)} events, more than the {slots} slots: pass more slots"
            )
        ids[i, : len(atoms)] = atoms[torch.argsort(onsets)]
    return ids


def sequence_points(ids: Tensor, num_atoms: int) -> Tensor:
    """Atom sequences ``ids`` ``(B, S)`` (``num_atoms``: no atom) as the points a flow on them lives
    on: one-hot over ``M + 1`` rows per slot scaled to +-1 ``(B, M + 1, S)`` (Analog Bits' scaling)."""
    return 2 * torch.nn.functional.one_hot(ids, num_atoms + 1).transpose(1, 2).to(torch.float32) - 1


def sequence_endpoint(logits: Tensor) -> Tensor:
    """The expected clean point ``2 softmax - 1`` ``(B, M + 1, S)`` of per-slot atom ``logits``: where a
    flow on :func:`sequence_points` heads from ``Z_t``, ``v = (endpoint - Z_t) / (1 - t)``."""
    return 2 * logits.softmax(1) - 1


def sequence_slots(widths: Tensor, length: int) -> int:
    """How many atoms a chain over ``length`` steps can hold at most: ``ceil(L / shortest width)``,
    the slots an atom sequence needs so that any sequence reaches the end (:func:`sequence_chain`)."""
    return -(-length // int(widths.detach().round().clamp(min=1).min()))


def sequence_chain(ids: Tensor, widths: Tensor, length: int) -> Tensor:
    """Binary chains ``(B, M, L = length)`` of atom sequences ``ids`` ``(B, S)``: each event starts
    where the one before it ends (step 0 for the first) until the timeline is covered; later ids,
    and ids ``>= M`` (no atom), are ignored. Every sequence that covers the timeline is a legal chain
    (:func:`best_chain`'s, the last event running past the end where it does); one that does not
    covers the timeline only as far as its atoms reach (count them with ``events.sum((1, 2))``)."""
    m = widths.shape[0]
    w = widths.detach().round().long().clamp(min=1)
    b, slots = ids.shape
    events = torch.zeros(b, m, length, device=ids.device)
    onset = torch.zeros(b, dtype=torch.long, device=ids.device)
    rows = torch.arange(b, device=ids.device)
    for s in range(slots):
        atom = ids[:, s]
        place = (atom < m) & (onset < length)
        safe = atom.clamp(max=m - 1)
        events[rows[place], safe[place], onset[place]] = 1.0
        onset = onset + torch.where(place, w[safe], 0)
    return events


def sequence_onsets(prob: Tensor, widths: Tensor, length: int) -> Tensor:
    """``(B, M, L = length)``: the probability that atom ``j`` starts at step ``k`` when every slot's
    atom is drawn on its own from ``prob`` ``(B, M + 1, S)`` or ``(B, M, S)`` (row ``M``: no atom,
    which the chain skips) and the chain is laid out as :func:`sequence_chain` lays it: each atom
    starts where the one before it ends. The expectation of :func:`sequence_chain`'s events under
    those draws, differentiable in ``prob``, so that another atom in one slot moves every later
    slot's onset."""
    m = widths.shape[0]
    w = widths.detach().round().long().clamp(min=1)
    b, _, slots = prob.shape
    start = torch.zeros(b, length, dtype=prob.dtype, device=prob.device)  # where slot s starts
    start[:, 0] = 1.0
    onsets = prob.new_zeros(b, m, length)
    # the atoms of each width that still ends inside the window (the same for every slot)
    groups = [(width, w == width) for width in w.unique().tolist() if width < length]
    for s in range(slots):
        p = prob[:, :m, s]
        onsets = onsets + p[:, :, None] * start[:, None]
        # "no atom" leaves the next slot's start where this one's is; an atom moves it by its
        # width, and a start past the end drops out
        nxt = prob[:, m:, s].sum(1, keepdim=True) * start
        for width, atoms in groups:
            moved = p[:, atoms].sum(1, keepdim=True) * start[:, : length - width]
            nxt = nxt + F.pad(moved, (width, 0))
        start = nxt
    return onsets


def straight_through_sequence(
    events: Tensor, points: Tensor, widths: Tensor | None = None, gradient: str = "slots"
) -> Tensor:
    """Chains ``events`` ``(B, M, L)`` decoded from a sequence flow's points ``(B, M + 1, S)`` (the
    :func:`sequence_chain` of their argmax) with a straight-through gradient through the slots'
    atom probabilities ``(points + 1) / 2`` (the softmax itself where the last Euler step lands on
    :func:`sequence_endpoint`). The forward value is exactly ``events``. ``gradient``:

    - ``"slots"``: the ``s``-th event's onset column reads as slot ``s``'s probabilities, so a
      gradient on another atom at that onset says "start this atom here instead"; the atoms after
      a changed one keep their onsets (a changed width would move them), the approximation.
    - ``"chain"`` (needs ``widths``): the events read as :func:`sequence_onsets`, the chain's
      expected onsets under the slots' draws, so the gradient also sees that another atom's width
      moves every later onset."""
    m = events.shape[1]
    prob = ((points[:, : m + 1] + 1) / 2).clamp(0, 1)
    if gradient == "chain":
        if widths is None:
            raise ValueError("gradient='chain' lays the slots out by the atoms' widths: pass widths")
        atoms = prob[:, :m] / prob[:, :m].sum(1, keepdim=True).clamp(min=1e-6)  # the argmax skips "none"
        soft = sequence_onsets(atoms, widths, events.shape[-1])
    elif gradient == "slots":
        onset = events.sum(1)  # (B, L): 1 where an event starts, in slot order
        slot = (onset.cumsum(-1) - 1).clamp(min=0).long()
        soft = prob[:, :m].gather(2, slot[:, None].expand(-1, m, -1)) * onset[:, None]
    else:
        raise ValueError(f"gradient must be one of {SEQUENCE_GRADIENTS}, got {gradient!r}")
    return events + (soft - soft.detach())


def bigram_costs(counts: Tensor, smoothing: float = 1.0) -> Tensor:
    """``(M, M)`` ``-log P(j' | j)`` in nats, ``P`` the bigram frequencies ``counts`` with ``smoothing``
    added to every pair (so a pair never seen costs much, not infinitely much): as
    :func:`best_chain`'s ``transition``, a Markov prior over which atom may follow which."""
    if smoothing <= 0:
        raise ValueError(
            f"smoothing must be > 0 (a pair never seen would cost infinitely much), got {smoothing}"
        )
    p = (counts + smoothing) / (counts.sum(1, keepdim=True) + smoothing * counts.shape[1])
    return -p.log()


def event_ends(effective_atoms: Tensor, widths: Tensor) -> tuple[Tensor, Tensor]:
    """Start points ``a_j = dt_j[:, 0]`` and end points ``b_j = dt_j[:, wbar_j - 1]``, ``(M, C)`` each."""
    last = (widths.detach().round().long() - 1).clamp(0, effective_atoms.shape[-1] - 1)
    end = effective_atoms.gather(-1, last[:, None, None].expand(-1, effective_atoms.shape[1], 1))[..., 0]
    return effective_atoms[..., 0], end


def continuity_costs(effective_atoms: Tensor, widths: Tensor) -> Tensor:
    """``(M, M)`` spatial continuity ``||b_j - a_j'||^2`` of atom ``j'`` right after atom ``j``:
    ``Psi_geo``'s spatial term for a pair of neighbouring events."""
    start, end = event_ends(effective_atoms, widths)
    return ((end[:, None] - start[None]) ** 2).sum(-1)


@torch.no_grad()
def tile(
    x: Tensor,
    valid: Tensor,
    effective_atoms: Tensor,
    widths: Tensor,
    event_cost: float,
    step_weights: Tensor | None = None,
    continuity: float = 0.0,
) -> Tensor:
    """The exact least-energy legal placement of trajectories ``x``: binary onsets ``(B, M, L)``.

    Among all chains of atoms that tile each trajectory (:func:`best_chain`), the one of least
    ``sum ||x - D(R)||^2 + event_cost * events + continuity * sum ||b_e - a_e'||^2`` (the last sum
    over neighbouring events). Times the step count that is ``Psi_rec + lambda_s Psi_sparse +
    lambda_g Psi_geo`` with ``continuity = lambda_g``: on a chain, ``Psi_geo``'s vacancy factor
    keeps only neighbours, and its temporal and overlap terms are zero (up to the overlap of the
    soft length masks). The matching costs take ``O(B M L K)``.

    Args:
        x: ``(B, C, L)`` trajectories; valid: ``(B, L)`` booleans (a prefix of each row).
        effective_atoms: ``(M, C, K)``; widths: ``(M,)`` integer lengths (rounded here).
        event_cost: the price of one event, in units of squared error.
        step_weights: ``(B, L)`` weight of each step's squared error (default 1).
        continuity: the weight of the spatial continuity of neighbouring events.
    """
    weights = valid.to(x.dtype) if step_weights is None else step_weights * valid
    cost = chain_event_costs(x, weights, effective_atoms, widths)
    w = widths.detach().round().clamp(1, effective_atoms.shape[-1])
    transition = continuity * continuity_costs(effective_atoms, w) if continuity else None
    return best_chain(cost + event_cost, valid, w, transition)


def chain_event_costs(x: Tensor, weights: Tensor, effective_atoms: Tensor, widths: Tensor) -> Tensor:
    """``(B, M, L)`` squared error of atom ``j`` over its integer length from step ``k`` against
    ``x`` ``(B, C, L)``, each step weighted by ``weights`` ``(B, L)``: on a chain, the events' costs
    sum to ``sum ||x - D(R)||^2`` (the atoms enter as constants)."""
    max_len = effective_atoms.shape[-1]
    w = widths.detach().round().clamp(1, max_len)
    hard = (torch.arange(max_len, device=x.device)[None] < w[:, None]).to(x.dtype)
    return event_costs(x, weights, effective_atoms.detach(), hard, mean=False)


class PlacementEncoder(nn.Module):
    """Amortized placement inference: a trajectory to onset logits ``l(x)``, ``(B, M, L)``.

    ``l_{j,k} = onset_k + a_{j,k} - s * (cost_{j,k} - min_j' cost_{j',k})``: a temporal conv net
    decides *whether* a primitive starts at ``k`` (``onset_k``, plus a per-atom correction
    ``a_{j,k}``), and the matching cost of every effective atom against the trajectory at ``k``
    decides *which*: the best-matching atom gets the onset logit, worse ones ``s`` per unit of
    extra cost less. Each ``q = sigmoid(l)`` is free to reach 0 or 1, so placements can become
    decisive.

    Args:
        channels: ``C``.
        num_atoms: ``M`` (the per-atom head is sliced when atoms are pruned).
        hidden: width of the conv net.
        init_rate: starting onset probability per step (about one event per ``1 / init_rate`` steps).
    """

    def __init__(
        self,
        channels: int,
        num_atoms: int,
        hidden: int = 64,
        init_rate: float = 0.1,
        init_match_scale: float = 10.0,
    ) -> None:
        super().__init__()
        self.inp = nn.Conv1d(channels + 1, hidden, 5, padding=2)
        self.blocks = nn.ModuleList(
            nn.Conv1d(hidden, hidden, 5, padding=2 * d, dilation=d) for d in (1, 2, 4, 8)
        )
        self.rate_head = nn.Conv1d(hidden, 1, 1)
        self.atom_head = nn.Conv1d(hidden, num_atoms, 1)
        nn.init.zeros_(self.atom_head.weight)
        nn.init.zeros_(self.atom_head.bias)
        nn.init.zeros_(self.rate_head.weight)
        nn.init.constant_(self.rate_head.bias, float(torch.logit(torch.tensor(init_rate))))
        # Start sharp: matching costs differ by O(1) in model units, so the best atom should win clearly.
        self.log_match_scale = nn.Parameter(torch.tensor(float(math.log(init_match_scale))))

    def forward(self, x: Tensor, valid: Tensor, effective_atoms: Tensor, soft_masks: Tensor) -> Tensor:
        """``(B, C, L)`` trajectory and ``(B, L)`` validity to ``(B, M, L)`` onset logits."""
        h = F.gelu(self.inp(torch.cat([x * valid[:, None], valid[:, None].to(x.dtype)], 1)))
        for block in self.blocks:
            h = h + F.gelu(block(h))
        # Matching cost of atom j at onset k: mean over its masked steps of ||x[k+s] - dt_j[s]||^2.
        cost = event_costs(x, valid, effective_atoms, soft_masks, mean=True)
        # Relative to the best atom at each onset: the best one gets the onset logit, the others less.
        relative = cost - cost.amin(dim=1, keepdim=True)
        return self.rate_head(h) + self.atom_head(h) - self.log_match_scale.exp() * relative

    @torch.no_grad()
    def keep(self, mask: Tensor) -> None:
        """Keep only the per-atom head rows where ``mask`` is True (atom pruning)."""
        head = nn.Conv1d(self.atom_head.in_channels, int(mask.sum()), 1).to(self.atom_head.weight)
        head.weight.copy_(self.atom_head.weight[mask])
        head.bias.copy_(self.atom_head.bias[mask])
        self.atom_head = head


class PlacementTable(nn.Module):
    """The paper's per-trajectory free logits ``l_i``, an ``(N, M, L)`` table for small fixed datasets."""

    def __init__(self, num_trajectories: int, num_atoms: int, length: int, init_rate: float = 0.1) -> None:
        super().__init__()
        init = float(torch.logit(torch.tensor(init_rate / num_atoms)))
        self.logits = nn.Parameter(init + 0.01 * torch.randn(num_trajectories, num_atoms, length))

    def forward(self, index: Tensor) -> Tensor:
        """``(B,)`` trajectory indices to their ``(B, M, L)`` logits."""
        if index is None:
            raise ValueError("placement='table' needs the trajectory index of every sample (index=...)")
        if int(index.max()) >= self.logits.shape[0] or int(index.min()) < 0:
            raise ValueError(
                f"trajectory index out of range 0..{self.logits.shape[0] - 1}: the table was built for "
                f"{self.logits.shape[0]} trajectories"
            )
        return self.logits[index]

    @torch.no_grad()
    def keep(self, mask: Tensor) -> None:
        self.logits = nn.Parameter(self.logits[:, mask].clone())
