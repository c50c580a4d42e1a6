"""The legality energy: factorised geometry equals the double sum; each term moves the right way."""

import pytest
import torch

from lerobot_sfm.energy import event_budget, geometry, geometry_literal, primitive_integrity, reconstruction
from lerobot_sfm.placement import gate
from lerobot_sfm.primitives import PrimitiveDictionary


def random_dictionary(m, c, k, seed):
    g = torch.Generator().manual_seed(seed)
    d = PrimitiveDictionary(m, c, k, alpha=3.0).double()
    with torch.no_grad():
        d.atoms.normal_(generator=g)
        d.width_logits.normal_(std=2.0, generator=g)
    return d, g


@pytest.mark.parametrize(
    "m,length,k,b,binary",
    [
        (1, 6, 3, 1, False),
        (3, 8, 4, 2, False),
        (5, 12, 6, 3, False),
        (8, 10, 10, 2, False),
        (4, 16, 5, 4, True),
    ],
)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_factorised_geometry_equals_literal_double_sum(m, length, k, b, binary, dtype):
    d, g = random_dictionary(m, 2, k, seed=m * 100 + length)
    p = torch.rand(b, m, length, generator=g, dtype=torch.float64)
    if binary:
        p = (p < 0.3).double()
    args = (d.effective_atoms(), d.integer_widths(), d.length_masks(), 0.7, 1.3)
    args = tuple(a.to(dtype) if torch.is_tensor(a) else a for a in args)
    fact = geometry(p.to(dtype), *args)
    lit = geometry_literal(p.to(dtype), *args)
    rel = ((fact - lit).abs() / lit.abs().clamp(min=1e-12)).max()
    assert rel < 1e-5, (fact, lit)


def test_factorised_geometry_gradients_match_literal():
    d, g = random_dictionary(4, 2, 5, seed=3)
    p = torch.rand(2, 4, 9, generator=g, dtype=torch.float64, requires_grad=True)
    grads = []
    for fn in (geometry, geometry_literal):
        d.zero_grad()
        p.grad = None
        fn(p, d.effective_atoms(), d.integer_widths(), d.length_masks(), 0.5, 0.5).sum().backward()
        grads.append((p.grad.clone(), d.atoms.grad.clone(), d.width_logits.grad.clone()))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-9)


def two_atom_dictionary(width: int = 4, jump: float = 0.0):
    """Atom 0 runs 0 -> 1 along x; atom 1 starts where atom 0 ends (plus ``jump``)."""
    d = PrimitiveDictionary(2, 2, width, alpha=50.0).double()
    with torch.no_grad():
        d.width_logits.fill_(20.0)  # both atoms have length `width`
        ramp = torch.linspace(0, 1, width, dtype=torch.float64)
        d.atoms.zero_()
        d.atoms[0, 0] = ramp
        d.atoms[1, 0] = ramp[-1] + jump + ramp
    return d


def geo_of(d, onsets, length=12, eta=1.0, rho=1.0):
    p = torch.zeros(1, 2, length, dtype=torch.float64)
    for j, k in onsets:
        p[0, j, k] = 1
    with torch.no_grad():
        return float(geometry(p, d.effective_atoms(), d.integer_widths(), d.length_masks(), eta, rho))


def test_continuous_join_costs_less_than_a_jump():
    assert geo_of(two_atom_dictionary(jump=0.0), [(0, 0), (1, 4)]) < geo_of(
        two_atom_dictionary(jump=1.0), [(0, 0), (1, 4)]
    )


def test_gap_and_overlap_cost_more_than_contiguity():
    d = two_atom_dictionary()
    contiguous = geo_of(d, [(0, 0), (1, 4)])
    assert geo_of(d, [(0, 0), (1, 6)]) > contiguous  # gap of two steps
    assert geo_of(d, [(0, 0), (1, 2)]) > contiguous  # overlap of two steps


def test_vacancy_only_couples_neighbours():
    d = two_atom_dictionary()
    # With a third event in between, the outer pair is not adjacent: only the two neighbour pairs count.
    three = geo_of(d, [(0, 0), (1, 4), (1, 8)], length=16)
    pairs = geo_of(d, [(0, 0), (1, 4)], length=16) + geo_of(d, [(1, 4), (1, 8)], length=16)
    assert three == pytest.approx(pairs)


def test_owner_change_inside_smooth_stretch_costs_more_than_at_a_kink():
    # A path that goes right for 6 steps, then turns sharply up: its velocity jumps between steps 6 and 7.
    steps = torch.tensor([[1.0, 0.0]] * 6 + [[0.0, 1.0]] * 6)
    x = torch.cat([torch.zeros(1, 2), steps.cumsum(0)])[:12].T[None].double()
    vel = torch.zeros_like(x)
    vel[..., 1:] = x.diff(dim=-1)  # displacement frame: the kink is a jump in velocity
    valid = torch.ones(1, 12, dtype=torch.bool)
    d = PrimitiveDictionary(2, 2, 12, alpha=50.0).double()
    with torch.no_grad():
        d.width_logits.fill_(20.0)

    def cost(switch: int) -> float:
        p = torch.zeros(1, 2, 12, dtype=torch.float64)
        p[0, 0, 0] = p[0, 1, switch] = 1
        g = gate(p, d.integer_widths(), d.length_masks())
        return float(primitive_integrity(g, vel, valid, tau=0.1).detach())

    assert cost(3) > 10 * cost(7)  # switching owner at step 3 (smooth) costs more than at the kink (7)


def test_event_budget_counts_events_and_has_gradient_at_zero():
    logits = torch.zeros(1, 3, 5, requires_grad=True)
    q = torch.sigmoid(logits)
    events = torch.zeros_like(q) + q - q.detach()
    events = events.clone()
    valid = torch.ones(1, 5, dtype=torch.bool)
    event_budget(events, valid).sum().backward()
    assert logits.grad.abs().min() > 0  # events that are off still feel the budget


def test_start_weight_scales_only_the_first_steps_error():
    x = torch.zeros(2, 2, 5)
    x_hat = torch.ones(2, 2, 5)  # squared error 2 per step
    valid = torch.ones(2, 5, dtype=torch.bool)
    valid[1, 3:] = False
    plain = reconstruction(x, x_hat, valid)
    weighted = reconstruction(x, x_hat, valid, start=5.0)
    assert torch.allclose(plain, torch.tensor([2.0, 2.0]))
    # step 0 counts 5 times: (5 * 2 + 4 * 2) / 5 and (5 * 2 + 2 * 2) / 3; the divisor stays the step count
    assert torch.allclose(weighted, torch.tensor([18 / 5, 14 / 3]))
