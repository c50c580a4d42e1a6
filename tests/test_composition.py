"""Synthesis D(R): every owned step is a verbatim column of its atom; the gate and decomposition."""

import pytest
import torch
from torch import Tensor

from lerobot_sfm.placement import decompose, gate, synthesize, tile, time_to_band
from lerobot_sfm.primitives import PrimitiveDictionary


def reference_owner(events: torch.Tensor, widths: torch.Tensor) -> dict[int, tuple[int, int]]:
    """Owner of every covered step of one trajectory, by brute force: latest onset, then lowest atom."""
    m, length = events.shape
    owner = {}
    for t in range(length):
        covering = [
            (k, j) for j in range(m) for k in range(length) if events[j, k] > 0.5 and k <= t < k + widths[j]
        ]
        if covering:
            k, j = max(covering, key=lambda kj: (kj[0], -kj[1]))
            owner[t] = (j, k)
    return owner


@pytest.mark.parametrize("seed", range(6))
def test_owned_steps_are_verbatim_atom_columns(seed):
    g = torch.Generator().manual_seed(seed)
    m, c, k_max, length, b = 1 + seed % 5, 1 + seed % 3, 2 + seed % 6, 12 + seed, 3
    d = PrimitiveDictionary(m, c, k_max)
    with torch.no_grad():
        d.atoms.normal_(generator=g)
        d.width_logits.normal_(std=2.0, generator=g)
    events = (torch.rand(b, m, length, generator=g) < 0.15).float()
    widths = d.integer_widths()
    atoms = d.effective_atoms()
    x = synthesize(gate(events, widths, d.length_masks()), atoms)
    wbar = widths.detach().round().long().tolist()
    for i in range(b):
        owner = reference_owner(events[i], wbar)
        for t in range(length):
            if t in owner:
                j, k = owner[t]
                assert torch.equal(x[i, :, t], atoms[j, :, t - k]), (i, t, j, k)
            else:
                assert torch.equal(x[i, :, t], torch.zeros(c)), (i, t)


def straight_through_events(*shape: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random logits and the binary straight-through placement they give, ``(B, M, L)``."""
    logits = torch.randn(*shape, requires_grad=True)
    q = torch.sigmoid(logits)
    return logits, (q > 0.5).float() + q - q.detach()


def test_gate_is_one_hot_forward_and_differentiable_backward():
    d = PrimitiveDictionary(3, 2, 4)
    logits, events = straight_through_events(2, 3, 10)
    g = gate(events, d.integer_widths(), d.length_masks())
    assert set(g.detach().sum((1, 2)).unique().tolist()) <= {0.0, 1.0}  # one owner or none per step
    synthesize(g, d.effective_atoms()).pow(2).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
    assert d.atoms.grad.abs().sum() > 0 and d.width_logits.grad.abs().sum() > 0


def test_gate_without_gradients_is_the_forward_value_of_the_gate_with_them():
    d = PrimitiveDictionary(5, 2, 4)
    _, events = straight_through_events(3, 5, 12)
    with_grad = gate(events, d.integer_widths(), d.length_masks())
    assert with_grad.requires_grad
    with torch.no_grad():  # the inference path skips the straight-through surrogate
        without = gate(events, d.integer_widths(), d.length_masks())
    assert not without.requires_grad and torch.equal(without, with_grad.detach())


def test_time_layout_to_band_layout():
    timeline = torch.randn(2, 3, 4, 9)  # (B, M, K, L): [s, t]
    band = time_to_band(timeline)  # (B, M, L, K): [k, s] = timeline[s, k + s]
    for k in range(9):
        for s in range(4):
            want = timeline[..., s, k + s] if k + s < 9 else torch.zeros(2, 3)
            assert torch.equal(band[..., k, s], want)


def test_decompose_lists_the_owning_events():
    d = PrimitiveDictionary(2, 1, 4)
    with torch.no_grad():
        d.width_logits.fill_(10.0)  # every atom has length 4
    events = torch.zeros(1, 2, 10)
    events[0, 0, 0] = events[0, 1, 4] = events[0, 0, 6] = 1
    (evs,) = decompose(gate(events, d.integer_widths(), d.length_masks()), d.integer_widths())
    assert [(e.atom, e.onset, e.length, e.owned) for e in evs] == [(0, 0, 4, 4), (1, 4, 4, 2), (0, 6, 4, 4)]


def test_integer_widths_are_straight_through():
    d = PrimitiveDictionary(4, 2, 8)
    w = d.integer_widths()
    assert torch.equal(w.detach(), w.detach().round())
    w.sum().backward()
    assert d.width_logits.grad.abs().min() > 0


def test_one_event_per_onset_keeps_the_strongest_and_the_gradients_of_silent_events():
    from lerobot_sfm.placement import one_per_onset

    logits = torch.tensor([[[2.0, -3.0], [3.0, -1.0], [1.0, -2.0]]], requires_grad=True)  # (1, M=3, L=2)
    q = torch.sigmoid(logits)
    fired = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]]])
    events = one_per_onset(fired + (q - q.detach()), logits)
    assert events.detach().tolist() == [
        [[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]
    ]  # atom 1 beats atom 0 at onset 0
    events.sum().backward()
    assert logits.grad[0, 0, 0] == 0  # the dropped loser
    assert (logits.grad[0, 2] != 0).all() and logits.grad[0, 1, 0] != 0  # silent events and the winner


def _tilings(widths: list[int], n: int, start: int = 0):
    """Every chain of atoms from ``start`` that covers steps ``0..n-1`` (the last may run past)."""
    if start >= n:
        yield []
        return
    for j, w in enumerate(widths):
        for rest in _tilings(widths, n, start + w):
            yield [(j, start), *rest]


@pytest.mark.parametrize(
    "event_cost, start_weight, continuity",
    [(0.0, 1.0, 0.0), (0.4, 1.0, 0.0), (0.4, 5.0, 0.0), (0.4, 1.0, 0.7)],
)
def test_tiling_is_the_least_energy_chain_of_atoms(event_cost, start_weight, continuity):
    """The dynamic programme against every legal tiling, enumerated, on short noisy paths."""
    g = torch.Generator().manual_seed(3)
    widths = torch.tensor([1.0, 2.0, 3.0, 3.0])
    masks = (torch.arange(4)[None] < widths[:, None]).float()
    atoms = torch.randn(4, 2, 4, generator=g) * masks[:, None]
    x = torch.randn(3, 2, 7, generator=g)
    valid = torch.ones(3, 7, dtype=torch.bool)
    valid[1, 5:] = False
    valid[2, 2:] = False
    weights = torch.ones(3, 7)
    weights[:, 0] = start_weight
    events = tile(x, valid, atoms, widths, event_cost, weights, continuity)

    def energy(row: int, ev: Tensor) -> float:
        x_hat = synthesize(gate(ev[None], widths, masks), atoms)
        err = ((x[row] - x_hat[0]) ** 2).sum(0) * weights[row] * valid[row]
        chain = sorted((int(k), int(j)) for j, k in ev.nonzero().tolist())
        seams = sum(  # end of one atom to the start of the next, written out
            float(((atoms[j, :, int(widths[j]) - 1] - atoms[j2, :, 0]) ** 2).sum())
            for (_, j), (_, j2) in zip(chain, chain[1:], strict=False)
        )
        return float(err.sum()) + event_cost * float(ev.sum()) + continuity * seams

    for row in range(3):
        n = int(valid[row].sum())
        best = float("inf")
        for chain in _tilings([int(w) for w in widths], n):
            ev = torch.zeros(4, 7)
            for j, k in chain:
                ev[j, k] = 1
            best = min(best, energy(row, ev))
        assert energy(row, events[row]) == pytest.approx(best, abs=1e-5), row
        onsets = events[row].sum(0).nonzero()[:, 0].tolist()
        assert onsets[0] == 0 and max(onsets) < n, "a chain from step 0, onsets on valid steps only"


def test_tiling_recovers_a_composition_of_the_atoms_exactly():
    g = torch.Generator().manual_seed(0)
    d = PrimitiveDictionary(5, 2, 4)
    with torch.no_grad():
        d.atoms.normal_(generator=g)
        d.width_logits.copy_(torch.tensor([-9.0, -0.7, 0.7, 9.0, 9.0]))  # lengths 1, 2, 3, 4, 4
    widths, atoms = d.integer_widths().detach(), d.effective_atoms().detach()
    truth = torch.zeros(4, 5, 20)
    for row in truth:
        t = 0
        while t < 20:
            j = int(torch.randint(5, (1,), generator=g))
            row[j, t] = 1
            t += round(float(widths[j]))
    x = synthesize(gate(truth, widths, d.length_masks().detach()), atoms)
    events = tile(x, torch.ones(4, 20, dtype=torch.bool), atoms, widths, event_cost=1e-3)
    x_hat = synthesize(gate(events, widths, d.length_masks().detach()), atoms)
    assert torch.allclose(x_hat, x, atol=1e-5)
    assert (events.sum((1, 2)) <= truth.sum((1, 2))).all(), "never more events than needed"


def test_categorical_onsets_are_one_draw_per_step_with_softmax_frequencies():
    from lerobot_sfm.placement import straight_through_categorical, with_no_onset

    logits = torch.tensor([[[1.0, -2.0, 0.5], [0.5, -1.0, 2.0], [-1.0, -3.0, 0.0]]])  # (1, M=3, L=3)
    probs = with_no_onset(logits).softmax(1)[:, :-1]
    draws = straight_through_categorical(
        logits.expand(20000, -1, -1), generator=torch.Generator().manual_seed(0)
    )
    assert set(draws.unique().tolist()) <= {0.0, 1.0}
    assert draws.sum(1).max() == 1  # at most one atom starts at a step
    torch.testing.assert_close(draws.mean(0, keepdim=True), probs, atol=0.012, rtol=0)


def test_categorical_onsets_at_their_mode_are_the_bernoulli_events_kept_one_per_onset():
    from lerobot_sfm.placement import one_per_onset, straight_through_bernoulli, straight_through_categorical

    logits = 2 * torch.randn(8, 5, 12, generator=torch.Generator().manual_seed(1))
    modal = straight_through_categorical(logits, sample=False)
    kept = one_per_onset(straight_through_bernoulli(logits, sample=False), logits)
    torch.testing.assert_close(modal, kept)
    assert 0 < modal.sum() < modal[:, 0].numel()  # some steps have an event, some none


def test_categorical_gradient_moves_probability_between_the_atoms_of_a_step():
    """An atom whose onset the loss wants gains probability at the expense of its step's other atoms
    (the Bernoulli's coins would leave them alone): "start this atom instead"."""
    from lerobot_sfm.placement import straight_through_bernoulli, straight_through_categorical

    for draw, others_move in ((straight_through_categorical, True), (straight_through_bernoulli, False)):
        logits = torch.zeros(1, 3, 1, requires_grad=True)
        (-draw(logits, sample=False)[0, 0, 0]).backward()  # the loss falls as atom 0's onset rises
        grad = logits.grad[0, :, 0]
        assert grad[0] < 0
        assert bool((grad[1:] > 0).all()) == others_move
        assert others_move or bool((grad[1:] == 0).all())
