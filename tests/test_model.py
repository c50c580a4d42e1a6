"""The joint model: gradients reach every part, sampling, pruning, determinism and bad input."""

import pytest
import torch
from torch import nn

from lerobot_sfm.dense import DenseFlowConfig, DenseFlowModel
from lerobot_sfm.flow import integrate, mean_over_draws, repeat_draws, shift_time, time_grid
from lerobot_sfm.model import SFMModel, SFMModelConfig, medoid, sample_flow
from lerobot_sfm.placement import (
    best_chain,
    bigram_costs,
    chain_sequence,
    chain_transitions,
    continuity_costs,
    event_ends,
    sequence_chain,
    sequence_slots,
    tile,
)
from lerobot_sfm.sequence import ChainSequenceFlow, SequenceComposer, fit_chain_flow


def small_model(**kw) -> SFMModel:
    cfg = dict(channels=2, length=16, num_atoms=8, max_atom_len=6, cond_dim=4, dim=32, depth=1, heads=2)
    cfg.update(kw)
    return SFMModel(SFMModelConfig(**cfg))


def batch(b=6, length=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, 2, length, generator=g).cumsum(-1) * 0.3
    return x, torch.randn(b, 4, generator=g)


def assert_legal_chains(events, widths, lengths):
    """Every row of ``events`` ``(B, M, L)`` is a gap-free chain from step 0 covering its length."""
    for row, n in zip(events, lengths, strict=True):
        atoms, onsets = row.nonzero(as_tuple=True)
        order = onsets.argsort()
        starts, ends = onsets[order], onsets[order] + widths[atoms[order]].long()
        assert starts[0] == 0 and (starts[1:] == ends[:-1]).all(), "each event starts where the last ends"
        assert ends[-1] >= n and starts[-1] < n, "the chain covers exactly the sampled length"


@pytest.mark.parametrize("onset_draw", ["bernoulli", "categorical"])
def test_joint_loss_sends_finite_nonzero_gradients_everywhere(onset_draw):
    torch.manual_seed(0)
    model = small_model(init_rate=0.3, onset_draw=onset_draw)
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    events = model.infer_placement(x).detach()
    assert events.sum() > 0 and events.sum(1).max() == 1  # training draws, at most one onset a step
    loss, parts = model.loss(x, cond=cond)
    assert loss.shape == (6,) and torch.isfinite(loss).all()
    loss.mean().backward()
    groups = {
        "atoms": [model.dictionary.atoms],
        "widths": [model.dictionary.width_logits],
        "placement encoder": list(model.placement.parameters()),
        "velocity network": list(model.velocity.parameters()),
    }
    for name, params in groups.items():
        grads = [p.grad for p in params if p.grad is not None]
        assert grads, f"no gradient reached the {name}"
        assert all(torch.isfinite(g).all() for g in grads), name
        assert sum(float(g.abs().sum()) for g in grads) > 0, f"zero gradient for the {name}"
    assert {"psi_rec", "psi_sparse", "psi_prim", "psi_geo", "flow", "psi_flow"} <= set(parts)
    # AdaLN-zero blocks and a zero head start as the identity: the context is felt after a few updates.
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(3):
        opt.step()
        model.zero_grad()
        model.loss(x, cond=cond)[0].mean().backward()
    assert sum(float(p.grad.abs().sum()) for p in model.context_encoder.parameters()) > 0


def test_detached_target_stops_flow_gradient_into_the_dictionary_side():
    torch.manual_seed(0)
    x, cond = batch()
    grads = {}
    for detach in (False, True):
        torch.manual_seed(1)
        model = small_model(detach_target=detach, init_rate=0.3)
        _, parts = model.loss(x, cond=cond)
        parts["flow"].mean().backward()
        grads[detach] = sum(
            float(p.grad.abs().sum()) for p in model.placement.parameters() if p.grad is not None
        )
    assert grads[False] > 0 and grads[True] == 0


def test_table_placement_is_the_per_trajectory_option():
    model = small_model(placement="table", num_trajectories=6)
    x, cond = batch()
    loss, _ = model.loss(x, cond=cond, index=torch.arange(6))
    loss.mean().backward()
    assert model.placement.logits.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="index"):
        model.loss(x, cond=cond)


@pytest.mark.parametrize("sampler", ["euler", "heun"])
def test_sampling_gives_binary_placements_and_real_compositions(sampler):
    model = small_model(sampler=sampler).eval()
    _, cond = batch(3)
    events = model.sample_placement(cond, num_samples=4, steps=3)
    assert events.shape == (12, 8, 16) and set(events.unique().tolist()) <= {0.0, 1.0}
    samples = model.generate(cond, num_samples=4, steps=3)
    assert samples.shape == (3, 4, 2, 16)


def test_samples_with_gradients_are_the_same_samples_and_reach_the_flow():
    """``grad=True`` (best-of-K tuning) draws exactly what sampling draws, and its thresholded events
    pass the gradient straight through to the flow's weights; without it nothing is recorded."""
    _, cond = batch(3)
    for model, rows in (
        (small_model().eval(), 8),
        (small_model(placement="tiling", flow_space="sequence").eval(), 9),  # through its slots' softmax
        (DenseFlowModel(DenseFlowConfig(2, 16, cond_dim=4, dim=32, depth=1, heads=2)).eval(), 2),
    ):
        noise = torch.randn(6, rows, 16)
        plain = model.generate(cond, 2, noise=noise, steps=3)
        assert not plain.requires_grad
        tracked = model.generate(cond, 2, noise=noise, steps=3, grad=True)
        torch.testing.assert_close(tracked.detach(), plain)
        tracked.pow(2).sum().backward()
        head = model.velocity.head.weight.grad  # zero-initialised, so only a real gradient moves it
        assert head is not None and head.abs().sum() > 0
    with pytest.raises(ValueError, match="grad=True needs placement='encoder'"):  # a placement flow's tiling
        small_model(placement="tiling").eval().generate(cond, 2, steps=3, grad=True)


def test_sequence_chain_straight_through_reads_each_onset_as_its_slots_atom_probabilities():
    """Forward: the chain exactly. Backward: the gradient on atom ``j`` at the ``s``-th onset is
    what slot ``s``'s probability of ``j`` receives; columns with no onset pass nothing."""
    from lerobot_sfm.placement import sequence_chain, straight_through_sequence

    widths = torch.tensor([2.0, 3.0, 1.0])
    points = torch.tensor(
        [[[0.8, -1.0, -1.0, 0.1], [-0.9, 0.6, -1.0, 0.0], [-0.9, -0.8, 1.0, 0.2], [-1.0, -1.0, -1.0, -0.3]]],
        requires_grad=True,
    )  # (1, M + 1 = 4, S = 4)
    events = sequence_chain(points[:, :3].argmax(1), widths, 6)  # atoms 0, 1, 2 at steps 0, 2, 5
    assert events.nonzero().tolist() == [[0, 0, 0], [0, 1, 2], [0, 2, 5]]
    st = straight_through_sequence(events, points)
    torch.testing.assert_close(st.detach(), events)
    upstream = torch.randn(1, 3, 6)
    (st * upstream).sum().backward()
    expected = torch.zeros(1, 4, 4)
    for s, k in enumerate(
        (0, 2, 5)
    ):  # slot s's event starts at step k; prob = (points + 1) / 2 inside (0, 1)
        expected[0, :3, s] = upstream[0, :, k] / 2
    torch.testing.assert_close(points.grad, expected)


def test_sequence_onsets_are_the_chains_expected_events_and_move_later_onsets():
    """One-hot slots give the chain itself; soft slots give the mean of the chains of independent
    draws (Monte Carlo), "no atom" skipped as :func:`sequence_chain` skips it; and the gradient of
    a later onset reaches an earlier slot's choice of width."""
    from lerobot_sfm.placement import sequence_chain, sequence_onsets, sequence_points

    widths = torch.tensor([2.0, 3.0, 1.0])
    ids = torch.tensor([[0, 1, 2, 3, 0, 0], [2, 2, 2, 2, 2, 2], [1, 3, 1, 0, 0, 0]])
    one_hot = (sequence_points(ids, 3) + 1) / 2
    assert torch.equal(sequence_onsets(one_hot, widths, 6), sequence_chain(ids, widths, 6))
    prob = torch.randn(2, 4, 6, generator=torch.Generator().manual_seed(0)).softmax(1)
    torch.manual_seed(0)
    draws = torch.distributions.Categorical(probs=prob.transpose(1, 2)).sample((4000,))
    mean = torch.stack([sequence_chain(d, widths, 6) for d in draws]).mean(0)
    torch.testing.assert_close(sequence_onsets(prob, widths, 6), mean, atol=0.04, rtol=0)
    # slot 0 picks atom 0 (2 wide) or atom 1 (3 wide): slot 1's atom 2 starts at step 2 or 3
    p = torch.zeros(1, 3, 2)
    p[0, :2, 0], p[0, 2, 1] = torch.tensor([0.5, 0.5]), 1.0
    p.requires_grad_(True)
    onsets = sequence_onsets(p, widths, 6)
    assert onsets[0, 2, 2].item() == onsets[0, 2, 3].item() == 0.5
    onsets[0, 2, 3].backward()
    assert p.grad[0, 1, 0] == 1.0 and p.grad[0, 0, 0] == 0.0  # a 3-wide first atom puts it at step 3


def test_sequence_chain_gradient_through_expected_onsets_keeps_the_chain_and_needs_widths():
    from lerobot_sfm.placement import sequence_chain, sequence_onsets, straight_through_sequence

    widths = torch.tensor([2.0, 3.0, 1.0])
    points = torch.randn(2, 4, 6, generator=torch.Generator().manual_seed(1)).tanh().requires_grad_(True)
    events = sequence_chain(points[:, :3].argmax(1), widths, 6)
    st = straight_through_sequence(events, points, widths, "chain")
    torch.testing.assert_close(st.detach(), events)
    upstream = torch.randn(2, 3, 6)
    (st * upstream).sum().backward()
    atoms = ((points + 1) / 2).clamp(0, 1)[:, :3].detach().requires_grad_(True)
    expected = sequence_onsets(atoms / atoms.sum(1, keepdim=True), widths, 6)
    (expected * upstream).sum().backward()
    torch.testing.assert_close(points.grad[:, :3], atoms.grad / 2)  # d prob / d points = 1/2 inside (0, 1)
    assert torch.equal(points.grad[:, 3], torch.zeros(2, 6))  # "no atom": the argmax never picks it
    with pytest.raises(ValueError, match="pass widths"):
        straight_through_sequence(events, points, gradient="chain")
    with pytest.raises(ValueError, match="must be one of"):
        straight_through_sequence(events, points, widths, "onsets")


def test_guidance_costs_two_network_calls_a_step_and_follows_its_formula():
    from lerobot_sfm.flow import guided

    calls = []

    def velocity(z, t, use_null):
        calls.append(use_null)
        return torch.full_like(z, 1.0 if use_null else 3.0)

    z = torch.zeros(2, 4)
    v = guided(velocity, 2.0)(z, torch.zeros(2))
    assert sorted(calls) == [False, True]  # one null and one conditional pass, not three
    assert torch.equal(v, torch.full_like(z, 1.0 + 2.0 * (3.0 - 1.0)))
    calls.clear()
    guided(velocity, 1.0)(z, torch.zeros(2))
    assert calls == [False]


def test_frozen_dictionary_computes_each_derived_tensor_once_and_only_inside_the_block():
    model = small_model().eval()
    d = model.dictionary
    with torch.no_grad():
        fresh = d.effective_atoms()
        with d.frozen():
            first = d.effective_atoms()
            assert d.effective_atoms() is first and torch.equal(first, fresh)  # computed once
            with d.frozen():  # nested: the outer block's tensors
                assert d.effective_atoms() is first
        d.atoms.add_(1.0)  # the parameters change after the block
        assert not torch.equal(d.effective_atoms(), first)
    with d.frozen():  # with gradients on nothing is kept: training sees its own graph
        assert d.effective_atoms().requires_grad and d.effective_atoms() is not d.effective_atoms()
    _, cond = batch(2)
    noise = torch.randn(2, 8, 16)
    with torch.no_grad():
        plain = model.decode(model.sample_placement(cond, 1, noise=noise), cond)
        with d.frozen():
            assert torch.equal(model.decode(model.sample_placement(cond, 1, noise=noise), cond), plain)


def test_fixed_noise_gives_identical_samples():
    model = small_model().eval()
    _, cond = batch(2)
    noise = torch.randn(4, 8, 16)
    a = model.generate(cond, 2, noise=noise)
    b = model.generate(cond, 2, noise=noise.clone())
    assert torch.equal(a, b)


def test_unconditional_generation_respects_the_sampled_length():
    model = small_model(cond_dim=0).eval()
    lengths = torch.tensor([5.0, 9.0, 16.0])
    events = model.sample_placement(
        None, num_samples=1, batch_size=3, valid_len=lengths, noise=torch.ones(3, 8, 16)
    )
    for row, n in zip(events, lengths.long(), strict=True):
        assert row[:, n:].sum() == 0 and row[:, :n].sum() > 0


@pytest.mark.parametrize("time_tokens", [False, True])
def test_pruning_removes_unused_atoms_and_the_model_still_runs(time_tokens):
    torch.manual_seed(0)
    model = small_model(time_tokens=time_tokens)
    x, cond = batch()
    usage = torch.zeros(8)
    usage[[1, 4, 6]] = torch.tensor([5.0, 3.0, 2.0])
    keep = model.prune(usage, min_fraction=0.0)
    assert keep.tolist() == [False, True, False, False, True, False, True, False]
    assert model.dictionary.num_atoms == 3
    loss, _ = model.loss(x, cond=cond)
    loss.mean().backward()
    assert model.eval().sample_placement(cond, steps=2).shape == (6, 3, 16)


def velocity(model: SFMModel, z, t, cond):
    return model.velocity_field(z, t, model.encode_context(cond))


def test_time_tokens_start_as_the_atom_token_network_and_treat_atoms_alike():
    """Registered last and zero-read: the same seed gives the same velocity at initialisation; the
    step tokens are built from atom embeddings, so permuting the atoms permutes the velocity rows."""
    z, t, cond = torch.randn(3, 8, 16), torch.rand(3), torch.randn(3, 4)
    nets = {}
    for flag in (False, True):
        torch.manual_seed(0)
        nets[flag] = small_model(time_tokens=flag)
    assert not any("step_" in n for n in nets[False].state_dict())
    with torch.no_grad():
        assert torch.equal(velocity(nets[True], z, t, cond), velocity(nets[False], z, t, cond))
    # open every zero-initialised gate and head: atoms stay interchangeable and the step tokens act
    model = nets[True]
    with torch.no_grad():
        for p in model.velocity.parameters():
            p.add_(0.1 * torch.randn_like(p))
        d = model.dictionary
        v = model.velocity(z, t, d.soft_widths(), d.effective_atoms(), model.context_encoder(cond))
        perm = torch.randperm(8)
        v_perm = model.velocity(
            z[:, perm], t, d.soft_widths()[perm], d.effective_atoms()[perm], model.context_encoder(cond)
        )
        assert torch.allclose(v_perm, v[:, perm], atol=1e-5)
        model.velocity.step_head.weight.zero_()  # read nothing back from the step tokens:
        model.velocity.step_head.bias.zero_()
        assert (velocity(model, z, t, cond) - v).abs().max() > 1e-3  # they were acting


def test_context_token_is_registered_last_and_carries_the_context():
    """The other layers get the seed's weights as without it; once the gates open, the velocity
    depends on the token (the context reaching the atoms through attention), and a dropped context
    enters the token as the null context."""
    z, t, cond = torch.randn(3, 8, 16), torch.rand(3), torch.randn(3, 4)
    nets = {}
    for flag in (False, True):
        torch.manual_seed(0)
        nets[flag] = small_model(context_token=flag)
    plain, with_token = (nets[flag].state_dict() for flag in (False, True))
    assert set(with_token) - set(plain) == {"velocity.context_token.weight", "velocity.context_token.bias"}
    assert all(torch.equal(plain[k], with_token[k]) for k in plain)
    model = nets[True]
    with torch.no_grad():
        for p in model.velocity.parameters():
            p.add_(0.1 * torch.randn_like(p))
        v = velocity(model, z, t, cond)
        model.velocity.context_token.weight.zero_()
        model.velocity.context_token.bias.zero_()
        assert (velocity(model, z, t, cond) - v).abs().max() > 1e-3, "the token was acting"
        d, h = model.dictionary, model.encode_context(cond)
        every = torch.ones(3, dtype=torch.bool)
        dropped = model.velocity(z, t, d.soft_widths(), d.effective_atoms(), h, every)
        assert torch.equal(dropped, model.velocity(z, t, d.soft_widths(), d.effective_atoms(), None))


def test_atom_usage_counts_owned_steps():
    model = small_model(init_rate=0.5)
    x, _ = batch()
    usage = model.atom_usage(x)
    assert usage.shape == (8,) and usage.sum() <= 6 * 16


def test_decompose_events_reconstruct_the_synthesis():
    model = small_model()
    events = torch.zeros(1, 8, 16)
    events[0, 2, 0] = events[0, 5, 7] = 1
    x, _ = model.compose(events)
    (evs,) = model.decompose(events)
    atoms = model.dictionary.effective_atoms()
    rebuilt = torch.zeros(2, 16)
    for e in evs:
        span = slice(e.onset, e.onset + e.owned)
        rebuilt[:, span] = atoms[e.atom, :, : e.owned]
    assert torch.equal(rebuilt, x[0].detach())


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda x: x.clone().index_fill_(2, torch.tensor([3]), float("nan")), "NaN or inf"),
        (lambda x: x.clone().index_fill_(2, torch.tensor([3]), float("inf")), "NaN or inf"),
        (lambda x: x[0], "rank"),
        (lambda x: torch.cat([x, x[:, :1]], 1), "3 coordinates but the dictionary composes 2"),
        (lambda x: x[..., :10], "10 steps but the timeline is length=16"),
    ],
)
def test_bad_trajectories_raise_value_errors_naming_the_problem(make, match):
    model = small_model()
    x, cond = batch()
    with pytest.raises(ValueError, match=match):
        model.loss(make(x), cond=cond)


def test_bad_config_and_context_raise_value_errors():
    with pytest.raises(ValueError, match="shorter than the longest atom"):
        SFMModelConfig(channels=2, length=8, max_atom_len=12)
    with pytest.raises(ValueError, match="onset_draw must be one of"):
        SFMModelConfig(channels=2, length=16, onset_draw="gumbel")
    for config in (SFMModelConfig, DenseFlowConfig):
        with pytest.raises(ValueError, match="flow_draws must be an integer >= 1"):
            config(channels=2, length=16, flow_draws=0)
    model = small_model()
    x, cond = batch()
    with pytest.raises(ValueError, match="context must be"):
        model.loss(x, cond=cond[:, :3])
    with pytest.raises(ValueError, match="context holds NaN"):
        model.loss(x, cond=cond.clone().fill_(float("nan")))


# the two flows that share the flow's options, each built with the given ones
FLOW_MODELS = {
    "sfm-tiling": lambda **kw: small_model(placement="tiling", **kw),
    "dense": lambda **kw: DenseFlowModel(DenseFlowConfig(2, 16, cond_dim=4, dim=32, depth=1, heads=2, **kw)),
}


@pytest.mark.parametrize("make", FLOW_MODELS.values(), ids=FLOW_MODELS.keys())
def test_flow_draws_average_each_trajectorys_flow_terms_over_independent_noise_draws(make):
    values = torch.tensor([1.0, 2.0, 5.0])  # the layout: each trajectory's draws sit together, in order
    assert repeat_draws(2, values)[0].tolist() == [1.0, 1.0, 2.0, 2.0, 5.0, 5.0]
    strided = torch.randn(3, 4).t()  # one draw hands back the tensor itself, strides and all, so randn_like
    assert repeat_draws(1, strided)[0] is strided  # of it draws the noise the code before the option drew
    assert torch.equal(mean_over_draws(repeat_draws(4, values)[0] * torch.tensor([0.5, 1.5] * 6), 4), values)
    x, cond = batch()
    losses, flows = {}, {}
    for k in (1, 8):
        torch.manual_seed(0)
        model = make(flow_draws=k)
        with torch.no_grad():
            # the velocity network's zero head would make every draw's loss the same |R - Z_0|^2 scale
            for p in model.velocity.parameters():
                p.add_(0.1 * torch.randn_like(p))
        runs = []
        for seed in range(24):
            torch.manual_seed(seed)
            loss, parts = model.loss(x, cond=cond)
            assert loss.shape == parts["flow"].shape == (6,)
            runs.append(parts)
        flows[k] = torch.stack([r["flow"] for r in runs])  # (seeds, B)
        losses[k] = runs
    if "psi_dec" in losses[1][0]:  # the tiling's dictionary side is deterministic and runs once
        assert torch.equal(losses[1][0]["psi_dec"], losses[8][5]["psi_dec"])
    # eight draws per trajectory: its flow term varies about sqrt(8) times less across seeds (pooled over
    # the batch, whose six trajectories' spreads differ) ...
    ratio = (flows[8].var(0).mean() / flows[1].var(0).mean()).sqrt()
    assert ratio < 0.6, ratio
    # ... around the same expectation (within 4 standard errors of the one-draw mean)
    gap = (flows[8].mean() - flows[1].mean()).abs()
    assert gap < 4 * (flows[1].var(0).mean() / flows[1].numel()).sqrt(), gap


def test_time_grid_is_uniform_unshifted_and_moves_towards_the_shifted_end():
    assert time_grid(4) == [0.0, 0.25, 0.5, 0.75, 1.0]
    u = torch.tensor(time_grid(8))
    assert shift_time(u, 1.0) is u, "no shift hands the times back untouched"
    for shift in (3.0, 1 / 3):
        grid = torch.tensor(time_grid(8, shift))
        assert grid[0] == 0 and grid[-1] == 1 and (grid.diff() > 0).all()
        inner = grid[1:-1] < u[1:-1] if shift > 1 else grid[1:-1] > u[1:-1]
        assert inner.all(), "a shift above 1 dwells near the noise (t = 0), below 1 near the data"
    # shift s and 1 / s are each other's mirror image about t = 1/2
    assert torch.allclose(shift_time(u, 3.0), 1 - shift_time(1 - u, 1 / 3), atol=1e-12)
    # a constant field lands on z0 + v whatever the grid, in as many calls as steps
    calls = []
    z = integrate(
        lambda z, t: calls.append(t[0].item()) or torch.ones_like(z), torch.zeros(2, 3), 5, shift=3.0
    )
    assert torch.allclose(z, torch.ones(2, 3)) and calls == pytest.approx(time_grid(5, 3.0)[:-1])
    with pytest.raises(ValueError, match="time_shift must be > 0"):
        shift_time(u, 0.0)


def test_a_path_started_from_a_guess_integrates_only_the_rest_of_the_flow():
    """``integrate(start=t0)`` visits the grid squeezed onto ``[t0, 1]`` in as many calls as steps;
    ``sample_flow(init=..., init_time=t0)`` starts there from ``(1 - t0) Z_0 + t0 init``, the point the
    training paths pass at ``t0``: an untrained network (zero velocity) leaves the path on it."""
    calls = []
    z = integrate(
        lambda z, t: calls.append(t[0].item()) or torch.ones_like(z), torch.zeros(2, 3), 4, start=0.6
    )
    assert torch.allclose(z, torch.full((2, 3), 0.4)) and calls == pytest.approx([0.6, 0.7, 0.8, 0.9])
    with pytest.raises(ValueError, match=r"start must be in \[0, 1\)"):
        integrate(lambda z, t: z, torch.zeros(1), 2, start=1.0)
    torch.manual_seed(0)
    model = DenseFlowModel(DenseFlowConfig(2, 16, cond_dim=4, dim=32, depth=1, heads=2)).eval()
    cond, noise, init = torch.randn(3, 4), torch.randn(6, 2, 16), torch.randn(6, 2, 16)
    z, _ = sample_flow(model, 2, cond, 2, noise=noise, init=init, init_time=0.75)
    torch.testing.assert_close(z, 0.25 * noise + 0.75 * init)
    # the known steps start on their own path, not on the guess's
    known, mask = torch.randn(3, 2, 16), (torch.arange(16) < 4)[None, None].expand(3, 1, -1)
    z, _ = sample_flow(
        model, 2, cond, 2, noise=noise, init=init, init_time=0.75, known=known, known_mask=mask
    )
    torch.testing.assert_close(z[..., :4], known.repeat_interleave(2, 0)[..., :4])
    torch.testing.assert_close(z[..., 4:], (0.25 * noise + 0.75 * init)[..., 4:])
    with pytest.raises(ValueError, match=r"init must be \(B \* num_samples, 2, L\)"):
        sample_flow(model, 2, cond, 2, init=init[:3])
    with pytest.raises(ValueError, match="pass init too"):
        sample_flow(model, 2, cond, 2, init_time=0.5)
    with pytest.raises(ValueError, match=r"init_time must be in \[0, 1\)"):
        sample_flow(model, 2, cond, 2, init=init, init_time=1.0)


@pytest.mark.parametrize("make", FLOW_MODELS.values(), ids=FLOW_MODELS.keys())
def test_time_shift_moves_training_times_and_the_sampler_grid_alike(make):
    x, cond = batch(b=256)
    seen = {}
    for shift in (1.0, 4.0):
        torch.manual_seed(0)
        model = make(time_shift=shift)
        times = []
        model.velocity.register_forward_pre_hook(
            lambda _, args, times=times: times.append(args[1].detach().clone())
        )
        model.loss(x, cond=cond)
        train = times.pop()
        model.eval().generate(cond[:2], 1)
        seen[shift] = train, torch.stack([t[0] for t in times])
    (uniform, grid_1), (shifted, grid_4) = seen[1.0], seen[4.0]
    # the same uniform draws, each moved by the shift: most of them now nearer the noise
    assert torch.allclose(shifted, shift_time(uniform, 4.0))
    assert shifted.median() < 0.3 < uniform.median()
    assert torch.allclose(grid_1, torch.tensor(time_grid(10)[:-1]))
    assert torch.allclose(grid_4, torch.tensor(time_grid(10, 4.0)[:-1]))
    for config in (SFMModelConfig, DenseFlowConfig):
        with pytest.raises(ValueError, match="time_shift must be > 0"):
            config(channels=2, length=16, time_shift=-1.0)


def test_sampling_bad_inputs_raise_value_errors():
    """sfm's sampler is the dense ablation's (``sample_flow``): the same checks, on placements."""
    model = small_model()
    _, cond = batch(2)
    m, length = model.dictionary.num_atoms, model.config.length
    with pytest.raises(ValueError, match=r"noise must be \(B \* num_samples, 8, L\)"):
        model.sample_placement(cond, 3, noise=torch.zeros(2, m, length))
    with pytest.raises(ValueError, match="valid_len must be"):
        model.sample_placement(cond, 3, valid_len=torch.full((2,), 8.0))
    with pytest.raises(ValueError, match=r"known must be \(B, 8, L\)"):
        model.sample_placement(cond, 1, known=torch.zeros(2, 2, length), known_mask=torch.ones(2, 1, length))
    with pytest.raises(ValueError, match="both or neither"):
        model.sample_placement(cond, 1, known_mask=torch.ones(2, 1, length))
    with pytest.raises(ValueError, match="known holds NaN"):
        model.sample_placement(
            cond, 1, known=torch.full((2, m, length), float("nan")), known_mask=torch.ones(2, 1, length)
        )
    tiling = small_model(placement="tiling")
    with pytest.raises(ValueError, match=r"start must be \(B, 2\)"):
        tiling.sample_placement(cond, 1, start=torch.zeros(2, 3), start_weight=1.0)
    with pytest.raises(ValueError, match="must be >= 0"):
        tiling.sample_placement(cond, 1, continuity=-1.0)
    with pytest.raises(ValueError, match="decode the tiling's chain"):
        model.sample_placement(cond, 1, continuity=1.0)  # the encoder's placement is thresholded
    with pytest.raises(ValueError, match="decode the tiling's chain"):
        model.sample_placement(cond, 1, each_step=True)
    with pytest.raises(ValueError, match="decode the tiling's chain"):
        model.sample_placement(cond, 1, transition=torch.zeros(m, m))
    with pytest.raises(ValueError, match=r"transition must be \(M, M\) = \(8, 8\)"):
        tiling.sample_placement(cond, 1, transition=torch.zeros(m, m + 1))
    with pytest.raises(ValueError, match="needs the 'euler' sampler"):
        tiling.sample_placement(cond, 1, each_step=True, sampler="heun")


def test_same_seed_same_loss_and_samples():
    x, cond = batch()
    out = []
    for _ in range(2):
        torch.manual_seed(123)
        model = small_model()
        loss, _ = model.loss(x, cond=cond)
        out.append((loss.detach(), model.eval().generate(cond, 2)))
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])


def test_residual_correction_learns_what_the_composition_misses_and_leaves_the_atoms_alone():
    torch.manual_seed(0)
    model = small_model(residual=True)
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    events = model.infer_placement(x, sample=False)
    composed, _ = model.compose(events)
    torch.testing.assert_close(model.decode(events, cond), composed)  # zero-initialised: no correction
    loss, parts = model.loss(x, cond=cond)
    assert parts["residual"].shape == (6,) and float(parts["residual"].mean()) > 0
    model.zero_grad()
    parts["residual"].mean().backward()
    assert model.dictionary.atoms.grad is None or float(model.dictionary.atoms.grad.abs().sum()) == 0, (
        "the correction's loss must not bend the atoms (its target is detached)"
    )
    assert float(model.residual.out.weight.grad.abs().sum()) > 0
    # fitted on the dictionary's explanation of x, it closes most of the gap
    opt = torch.optim.Adam(model.residual.parameters(), lr=3e-3)
    first = float(parts["residual"].mean())
    for _ in range(150):
        opt.zero_grad()
        model.loss(x, cond=cond)[1]["residual"].mean().backward()
        opt.step()
    assert float(model.loss(x, cond=cond)[1]["residual"].mean()) < 0.5 * first
    assert model.generate(cond, num_samples=2).shape == (6, 2, 2, 16)


def test_context_probe_reads_the_trajectory_out_of_the_context_in_training_only():
    torch.manual_seed(0)
    model = small_model(placement="tiling", context_probe=0.5)
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    loss, parts = model.loss(x, cond=cond)
    assert parts["probe"].shape == (6,) and float(parts["probe"].mean()) > 0
    torch.testing.assert_close(
        loss, parts["psi_dec"] + parts["flow"] + 0.1 * parts["psi_flow"] + 0.5 * parts["probe"]
    )
    parts["probe"].mean().backward()
    assert float(model.context_readout.weight.grad.abs().sum()) > 0
    assert sum(float(p.grad.abs().sum()) for p in model.context_encoder.parameters()) > 0, (
        "h must learn from it"
    )
    assert all(p.grad is None for p in model.velocity.parameters()), "the read-out must not touch the flow"
    # fitted, it says the trajectories from their contexts
    opt = torch.optim.Adam(
        [*model.context_encoder.parameters(), *model.context_readout.parameters()], lr=1e-2
    )
    first = float(parts["probe"].mean())
    for _ in range(100):
        opt.zero_grad()
        model.loss(x, cond=cond)[1]["probe"].mean().backward()
        opt.step()
    assert float(model.loss(x, cond=cond)[1]["probe"].mean()) < 0.2 * first
    # sampling never reads it: the same weights without the read-out give the same chunks
    plain = small_model(placement="tiling")
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("context_readout")}
    plain.load_state_dict(state)
    noise = torch.randn(6, 8, 16)
    torch.testing.assert_close(model.generate(cond, noise=noise), plain.generate(cond, noise=noise))
    with pytest.raises(ValueError, match="context_probe must be >= 0"):
        small_model(context_probe=-1.0)
    with pytest.raises(ValueError, match="needs a conditional model"):
        small_model(context_probe=1.0, cond_dim=0)


def test_context_hint_gives_each_atom_token_its_match_to_the_read_out():
    torch.manual_seed(0)
    x, cond = batch()
    hinted = small_model(placement="tiling", context_probe=1.0, context_hint=True)
    hinted.dictionary.init_from_segments(x)
    h = hinted.encode_context(cond)
    read = hinted.context_readout_trajectory(h)
    match = hinted.context_match(h)
    d = hinted.dictionary
    j, k = 3, 5  # atom 3 at onset 5, by hand: its mean squared gap to the read-out over its steps
    mask = d.length_masks()[j]
    steps = torch.arange(d.max_len)
    inside = (k + steps) < 16
    gap = ((read[0][:, (k + steps)[inside]] - d.effective_atoms()[j][:, inside]) ** 2).sum(0)
    torch.testing.assert_close(match[0, j, k], (gap * mask[inside]).sum() / mask[inside].sum())
    # zero-initialised: before training the hint changes nothing
    plain = small_model(placement="tiling", context_probe=1.0)
    plain.load_state_dict({k: v for k, v in hinted.state_dict().items() if "hint_in" not in k})
    z, t = torch.randn(6, 8, 16), torch.rand(6)
    torch.testing.assert_close(hinted.velocity_field(z, t, h), plain.velocity_field(z, t, h))
    opt = torch.optim.SGD(hinted.parameters(), lr=0.1)  # past the zero head, the loss reaches the hint
    for _ in range(3):
        opt.zero_grad()
        hinted.loss(x, cond=cond)[0].mean().backward()
        opt.step()
    assert float(hinted.velocity.hint_in.weight.grad.abs().sum()) > 0, (
        "the flow's loss trains the hint's embedding"
    )
    with torch.no_grad():
        hinted.velocity.hint_in.weight.normal_()
    other = hinted.encode_context(cond.flip(0))
    assert not torch.allclose(hinted.velocity_field(z, t, h), hinted.velocity_field(z, t, other))
    # the null context (guidance, context dropout) carries no hint: the field no longer reads the context
    null = torch.ones(6, dtype=torch.bool)
    torch.testing.assert_close(hinted.velocity_field(z, t, h, null), hinted.velocity_field(z, t, other, null))
    with pytest.raises(ValueError, match="set context_probe > 0"):
        small_model(context_hint=True)


def test_tiling_placement_learns_the_atoms_without_an_encoder():
    torch.manual_seed(0)
    model = small_model(placement="tiling")
    assert model.placement is None
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    events = model.infer_placement(x)
    assert not events.requires_grad and set(events.unique().tolist()) <= {0.0, 1.0}
    first = model.energy(x, torch.ones(6, 16, dtype=torch.bool), events)[1]["rec"].mean()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(30):
        loss, parts = model.loss(x, cond=cond)
        opt.zero_grad()
        loss.mean().backward()
        assert model.dictionary.atoms.grad.abs().sum() > 0
        opt.step()
    assert float(parts["psi_rec"].mean()) < 0.8 * float(first), "the atoms fit the data they tile"
    # the tiling follows the timeline it is given (any length >= K), like the encoder
    longer = model.infer_placement(torch.randn(2, 2, 24).cumsum(-1))
    assert longer.shape == (2, 8, 24) and longer[:, :, 0].sum() == 2


def test_tiling_model_samples_legal_chains_that_follow_the_flow():
    torch.manual_seed(0)
    model = small_model(placement="tiling")
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    lengths = torch.tensor([16.0, 11.0, 7.0]).repeat_interleave(2)
    events = model.sample_placement(cond[:3], 2, valid_len=lengths)
    widths = model.dictionary.integer_widths().round()
    assert_legal_chains(events, widths, lengths.long().tolist())
    # the chain nearest the endpoint: where the endpoint is itself a chain, the chain is returned
    chain = events[:1]
    z1 = chain + 0.2 * torch.randn_like(chain).clamp(-1, 1)
    assert torch.equal(best_chain(1 - 2 * z1, torch.ones(1, 16, dtype=torch.bool), widths), chain)


def chain_order(row: torch.Tensor) -> list[int]:
    """The atoms of one binary placement ``(M, L)``, in onset order."""
    atoms, onsets = row.nonzero(as_tuple=True)
    return atoms[onsets.argsort()].tolist()


def seeded_tiling():
    """A tiling model with data-seeded atoms, its batch, one source noise and the plain chunk of it."""
    torch.manual_seed(0)
    model = small_model(placement="tiling")
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    noise = torch.randn(6, 8, 16)
    return model, x, cond, noise, model.sample_placement(cond, noise=noise)


def test_tiling_decoding_prices_continuity_and_a_known_start():
    """Priced far above the flow's endpoint, each term picks the chain it asks for: the first atom
    whose start point is nearest ``start``, and the chain with the least summed gap between
    neighbouring atoms (the exact minimum over legal chains); at weight 0 nothing changes."""
    model, x, cond, noise, plain = seeded_tiling()
    atoms, widths = model.dictionary.effective_atoms().detach(), model.dictionary.integer_widths().detach()
    unpriced = model.sample_placement(cond, noise=noise, start=torch.zeros(6, 2), start_weight=0.0)
    assert torch.equal(unpriced, plain)

    start = 2 * torch.randn(6, 2)
    anchored = model.sample_placement(cond, noise=noise, start=start, start_weight=1e6)
    nearest = ((event_ends(atoms, widths)[0][None] - start[:, None]) ** 2).sum(-1).argmin(1)
    assert [chain_order(r)[0] for r in anchored] == nearest.tolist()
    assert [chain_order(r)[0] for r in plain] != nearest.tolist(), "the flow alone starts elsewhere"

    gaps = continuity_costs(atoms, widths)

    def summed_gap(events):
        orders = map(chain_order, events)
        return torch.tensor([sum(float(gaps[a, b]) for a, b in zip(o, o[1:], strict=False)) for o in orders])

    smooth = model.sample_placement(cond, noise=noise, continuity=1e6)
    everywhere = torch.ones(6, 16, dtype=torch.bool)
    least = best_chain(torch.zeros(6, 8, 16), everywhere, widths, gaps)
    torch.testing.assert_close(summed_gap(smooth), summed_gap(least))
    assert (summed_gap(plain) > summed_gap(least) + 1e-6).any(), "the flow alone leaves gaps"
    assert_legal_chains(smooth, widths.round(), [16] * 6)


def test_tiling_decoding_prices_a_target_trajectory():
    """Priced far above the flow's endpoint, a target's squared error picks the chain that tiles
    the target best (``tile`` with no event cost); a composed chain as target comes back exactly; at
    weight 0 nothing changes; a target of the wrong shape or a weight without one is refused."""
    model, x, cond, noise, plain = seeded_tiling()
    atoms, widths = model.dictionary.effective_atoms().detach(), model.dictionary.integer_widths().detach()
    assert torch.equal(model.sample_placement(cond, noise=noise, target=x, target_weight=0.0), plain)

    everywhere = torch.ones(6, 16, dtype=torch.bool)
    fitted = model.sample_placement(cond, noise=noise, target=x, target_weight=1e6)
    assert torch.equal(fitted, tile(x, everywhere, atoms, widths, event_cost=0.0))
    assert not torch.equal(fitted, plain), "the flow alone says other chains"
    composed = model.decode(plain, cond)
    assert torch.equal(model.sample_placement(cond, noise=noise, target=composed, target_weight=1e6), plain)
    with pytest.raises(ValueError, match=r"target must be \(6, 2, 16\)"):
        model.sample_placement(cond, noise=noise, target=x[:, :, :8], target_weight=1.0)
    with pytest.raises(ValueError, match="pass target"):
        model.sample_placement(cond, noise=noise, target_weight=1.0)


def test_decoding_the_chain_at_every_step():
    """``each_step``: every Euler step heads for the legal chain nearest the flow's endpoint. One
    step is then the plain decoding exactly (both decode the endpoint at ``t = 0``); with more, the
    path's last point is that step's chain itself, and the samples differ from the plain
    decoding's (the option is not a no-op), all legal chains."""
    torch.manual_seed(0)
    model = small_model(placement="tiling")
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    with torch.no_grad():  # an untrained head predicts zero velocity: give the flow something to say
        for p in model.velocity.parameters():
            p.add_(0.3 * torch.randn_like(p))
    widths = model.dictionary.integer_widths().detach()
    noise = torch.randn(6, 8, 16)
    one = dict(cond=cond, noise=noise, steps=1)
    assert torch.equal(model.sample_placement(**one, each_step=True), model.sample_placement(**one))

    plain = model.sample_placement(cond, noise=noise, steps=6)
    snapped = model.sample_placement(cond, noise=noise, steps=6, each_step=True)
    assert not torch.equal(snapped, plain)
    assert_legal_chains(snapped, widths.round(), [16] * 6)

    seen = []

    def chain(endpoint, inside):
        seen.append(best_chain(1 - 2 * endpoint, inside[:, 0] > 0, widths))
        return seen[-1]

    z1, _ = sample_flow(model, 8, cond, noise=noise, steps=6, snap=chain)
    assert len(seen) == 6
    torch.testing.assert_close(z1, seen[-1], rtol=0, atol=1e-6)  # lands on it, to float rounding
    assert torch.equal(snapped, seen[-1]), "the sampler's chain is the last step's"


def test_medoid_is_the_sample_nearest_the_others():
    samples = torch.tensor([[0.0, 1.0, 1.1, 5.0], [3.0, -1.0, 0.0, 0.5]])[..., None, None]
    # summed squared distances to the others: row 0 27.21, 17.01, 16.43, 56.21; row 1 31.25, 19.25,
    # 10.25, 8.75 (the mean of row 1, 0.625, is none of its samples)
    assert medoid(samples).tolist() == [2, 3]


def tiling_model_with_a_random_head(flow_output: str):
    """A tiling model whose network output is not zero (so identities checked on it can fail), and
    a point ``(z, t, h)`` with ``t < 0.9`` (the velocity's ``1 - t`` clamp is not reached)."""
    torch.manual_seed(0)
    model = small_model(placement="tiling", flow_output=flow_output)
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    with torch.no_grad():
        model.velocity.head.weight.normal_(0, 0.5)
        model.velocity.head.bias.normal_(0, 0.5)
    return model, torch.randn(6, 8, 16), 0.9 * torch.rand(6), model.encode_context(cond)


def test_posterior_output_is_the_same_flow_with_its_velocity_from_the_onset_posterior():
    model, z, t, h = tiling_model_with_a_random_head("posterior")
    logits = model.flow_head(z, t, h)
    p = torch.softmax(torch.cat([logits, torch.zeros(6, 1, 16)], 1), 1)
    v = model.velocity_field(z, t, h)
    torch.testing.assert_close(v, (p[:, :8] - z) / (1 - t).view(-1, 1, 1))
    # so the endpoint R_flow = Z_t + (1 - t) v is the posterior, and Euler's last step lands on it
    r_flow = z + (1 - t).view(-1, 1, 1) * v
    torch.testing.assert_close(r_flow, p[:, :8])
    assert (r_flow >= 0).all() and (r_flow.sum(1) < 1).all(), "atoms share each step with 'no onset'"
    with pytest.raises(ValueError, match="sampler='heun' needs flow_output='velocity'"):
        small_model(flow_output="posterior", sampler="heun")
    with pytest.raises(ValueError, match="flow_output must be one of"):
        small_model(flow_output="logits")


def test_endpoint_output_is_the_same_flow_with_its_velocity_from_the_predicted_endpoint():
    model, z, t, h = tiling_model_with_a_random_head("endpoint")
    r_hat = model.flow_head(z, t, h)
    v = model.velocity_field(z, t, h)
    torch.testing.assert_close(v, (r_hat - z) / (1 - t).view(-1, 1, 1))
    torch.testing.assert_close(z + (1 - t).view(-1, 1, 1) * v, r_hat)
    # near t = 1 the division is bounded (the loss weighs 1 - t >= 0.05), and stays finite at t = 1
    v1 = model.velocity_field(z, torch.ones(6), h)
    torch.testing.assert_close(v1, (model.flow_head(z, torch.ones(6), h) - z) / 0.05)
    with pytest.raises(ValueError, match="sampler='heun' needs flow_output='velocity'"):
        small_model(flow_output="endpoint", sampler="heun")


@pytest.mark.parametrize("flow_output", ["posterior", "endpoint"])
def test_endpoint_parameterised_flows_learn_which_atom_starts_where(flow_output):
    """Trained on the tiling's chains, the flow's loss (cross-entropy, or the velocity regression
    through the predicted endpoint) falls, the dictionary still learns (the flow's loss does not
    reach it: the tiling's chains are constants) and samples are legal chains."""
    torch.manual_seed(0)
    model = small_model(placement="tiling", flow_output=flow_output)
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)  # 1e-2 diverges on some seeds

    def flow_loss() -> float:  # on the same noise and times each call: one batch's t is too noisy
        with torch.no_grad(), torch.random.fork_rng():
            torch.manual_seed(1)
            return sum(float(model.loss(x, cond=cond)[1]["flow"].mean()) for _ in range(8)) / 8

    before = flow_loss()
    for step in range(60):
        loss, parts = model.loss(x, cond=cond)
        opt.zero_grad()
        if step == 0:
            parts["flow"].mean().backward(retain_graph=True)
            assert model.dictionary.atoms.grad is None or float(model.dictionary.atoms.grad.abs().sum()) == 0
            assert float(model.velocity.head.weight.grad.abs().sum()) > 0
            opt.zero_grad()
        loss.mean().backward()
        nn.utils.clip_grad_norm_(model.parameters(), 1.0)  # as lerobot_sfm.train.fit and the policy do
        opt.step()
    after = flow_loss()
    assert after < 0.5 * before, (before, after)
    assert_legal_chains(model.sample_placement(cond, 2), model.dictionary.integer_widths().round(), [16] * 12)


@pytest.mark.parametrize("kind", ["sfm", "dense"])
def test_self_conditioning_reads_the_previous_estimate_in_training_and_sampling(kind):
    """Both flows: the embedding starts at zero (weights otherwise as without the option), the loss
    trains it, and the sampler hands each step the endpoint the step before implied."""

    def make(**kw):
        torch.manual_seed(0)
        if kind == "sfm":
            return small_model(placement="tiling", **kw)
        return DenseFlowModel(DenseFlowConfig(2, 16, 4, dim=32, depth=1, heads=2, **kw))

    plain, model = make(), make(self_condition=True)
    rows = 8 if kind == "sfm" else 2
    extra = {k: v for k, v in model.state_dict().items() if k not in plain.state_dict()}
    assert set(extra) == {"velocity.previous_in.weight", "velocity.previous_in.bias"}
    for name, value in plain.state_dict().items():
        torch.testing.assert_close(model.state_dict()[name], value, msg=f"{name} moved with the option")
    x, cond = batch()
    if kind == "sfm":
        model.dictionary.init_from_segments(x)
    h = model.encode_context(cond)
    z, t, previous = torch.randn(6, rows, 16), torch.rand(6), torch.randn(6, rows, 16)
    torch.testing.assert_close(
        model.velocity_field(z, t, h, previous=previous), model.velocity_field(z, t, h)
    )
    opt = torch.optim.SGD(model.parameters(), lr=0.1)  # past the zero head, the loss reaches the embedding
    for _ in range(3):
        opt.zero_grad()
        model.loss(x, cond=cond)[0].mean().backward()
        opt.step()
    assert float(model.velocity.previous_in.weight.grad.abs().sum()) > 0, "the loss trains the embedding"
    assert not torch.allclose(model.velocity_field(z, t, h, previous=previous), model.velocity_field(z, t, h))
    with pytest.raises(ValueError, match="self_condition=True"):
        plain.velocity_field(z, t, h, previous=previous)

    # sampling: record what each network call was handed, against the endpoint of the call before
    calls, field = [], model.velocity_field

    def recording(z, t, h, drop=None, valid_len=None, previous=None):
        v = field(z, t, h, drop, valid_len, previous)
        calls.append((z, t, previous, v))
        return v

    model.velocity_field = recording
    with torch.no_grad():
        sample_flow(model, rows, cond[:2], num_samples=3, steps=4)
    assert len(calls) == 4 and calls[0][2] is None, "one call a step, the first with no estimate"
    for (z, t, _, v), (_, _, handed, _) in zip(calls[:-1], calls[1:], strict=True):
        torch.testing.assert_close(handed, z + (1 - t).view(-1, 1, 1) * v)


def test_self_conditioning_input_keeps_a_random_share_of_rows_without_gradient():
    from lerobot_sfm.flow import self_conditioning_input

    w = torch.ones(3, requires_grad=True)
    estimate = torch.arange(1.0, 401.0).view(400, 1) * w  # a first pass with a graph
    torch.manual_seed(0)
    out = self_conditioning_input(lambda: estimate, rate=0.5)
    kept = (out != 0).all(-1)
    assert not out.requires_grad, "the estimate enters as a constant"
    torch.testing.assert_close(out[kept], estimate[kept].detach())
    assert (out[~kept] == 0).all()
    assert 150 < int(kept.sum()) < 250, "about half the rows"
    assert (self_conditioning_input(lambda: estimate, rate=0.0) == 0).all()


def chain_of(pairs: list[tuple[int, int]], m: int = 3, length: int = 10) -> torch.Tensor:
    """``(M, L)`` binary placement of events ``(atom, onset)``."""
    events = torch.zeros(m, length)
    for atom, onset in pairs:
        events[atom, onset] = 1.0
    return events


def test_chain_transitions_count_each_next_event_and_bigram_costs_are_smoothed_frequencies():
    events = torch.stack([chain_of([(0, 3), (2, 0), (1, 5)]), chain_of([(0, 0), (1, 4)]), chain_of([(1, 0)])])
    counts = chain_transitions(events)
    expected = torch.zeros(3, 3)
    expected[2, 0], expected[0, 1] = 1, 2  # by onset: 2 -> 0 -> 1, then 0 -> 1; one event has no pair
    torch.testing.assert_close(counts, expected)
    costs = bigram_costs(counts, smoothing=1.0)
    torch.testing.assert_close(costs[0], -torch.tensor([1 / 5, 3 / 5, 1 / 5]).log())
    torch.testing.assert_close(
        costs[1], torch.full((3,), float(torch.tensor(3.0).log()))
    )  # never left: uniform
    with pytest.raises(ValueError, match="smoothing must be > 0"):
        bigram_costs(counts, smoothing=0.0)


def test_a_transition_price_steers_the_sampled_chain_away_from_a_pair():
    torch.manual_seed(0)
    model = small_model(placement="tiling").eval()
    x, cond = batch()
    model.dictionary.init_from_segments(x)
    noise = torch.randn(6, 8, 16, generator=torch.Generator().manual_seed(1))
    free = model.sample_placement(cond, 1, noise=noise)
    pairs = chain_transitions(free)
    j, k = divmod(int(pairs.argmax()), 8)
    assert pairs[j, k] > 0
    price = torch.zeros(8, 8)
    price[j, k] = 1e3
    steered = model.sample_placement(cond, 1, noise=noise, transition=price)
    assert chain_transitions(steered)[j, k] == 0, "the priced pair no longer follows itself"
    assert_legal_chains(steered, model.dictionary.integer_widths(), [16] * 6)
    torch.testing.assert_close(
        model.sample_placement(cond, 1, noise=noise, transition=torch.zeros(8, 8)), free
    )


# ------------------------------------------------------- chains as atom sequences, and the flow on them
def tiling_model(length=24) -> SFMModel:
    torch.manual_seed(0)
    config = SFMModelConfig(
        channels=2,
        length=length,
        num_atoms=6,
        max_atom_len=6,
        cond_dim=0,
        dim=32,
        depth=1,
        heads=2,
        placement="tiling",
        sample_steps=4,
    )
    model = SFMModel(config)
    x = torch.randn(8, 2, length, generator=torch.Generator().manual_seed(1)).cumsum(-1) * 0.3
    model.dictionary.init_from_segments(x)
    return model.eval()


def test_a_chain_and_its_atom_sequence_round_trip_and_any_sequence_is_a_legal_chain():
    widths = torch.tensor([3.0, 5.0, 2.0, 4.0])
    cost = torch.randn(5, 4, 20, generator=torch.Generator().manual_seed(0))
    chains = best_chain(cost, torch.ones(5, 20, dtype=torch.bool), widths)
    slots = sequence_slots(widths, 20)
    assert slots == 10 and sequence_slots(torch.tensor([3.0, 7.0]), 20) == 7  # ceil(20 / shortest width)
    ids = chain_sequence(chains, slots)
    assert ids.shape == (5, slots) and (ids[:, 0] < 4).all()
    assert ((ids == 4).long().diff(dim=1) >= 0).all(), "'none' (= M) only after the last event"
    torch.testing.assert_close(sequence_chain(ids, widths, 20), chains)

    anything = torch.randint(4, (50, slots), generator=torch.Generator().manual_seed(1))
    assert_legal_chains(sequence_chain(anything, widths, 20), widths, [20] * 50)
    # ids past the covered timeline and "none" ids are ignored
    longer = torch.cat([ids.clamp(max=3), torch.zeros(5, 3, dtype=torch.long)], dim=1)
    covered = sequence_chain(longer, widths, 20)
    assert_legal_chains(covered, widths, [20] * 5)
    torch.testing.assert_close(sequence_chain(torch.full((2, slots), 4), widths, 20), torch.zeros(2, 4, 20))
    with pytest.raises(ValueError, match="more than the 2 slots: pass more slots"):
        chain_sequence(chains, 2)


def test_the_sequence_flow_learns_its_chains_and_every_sample_is_a_legal_chain():
    model = tiling_model()
    widths = model.dictionary.integer_widths()
    torch.manual_seed(2)
    flow = ChainSequenceFlow.for_model(model)
    assert flow.slots == -(-24 // int(widths.round().min()))
    chains = best_chain(
        torch.randn(4, 6, 24, generator=torch.Generator().manual_seed(3)),
        torch.ones(4, 24, dtype=torch.bool),
        widths,
    )
    ids = flow.encode(chains)
    t = torch.full((4,), 0.9)

    @torch.no_grad()
    def late_logits():  # an endpoint estimate late on the path, from the same noise each time
        return flow.logits(flow.noisy(ids, t, torch.Generator().manual_seed(5)), t)

    before = float(torch.nn.functional.cross_entropy(late_logits(), ids))
    assert fit_chain_flow(flow, chains, steps=150, batch_size=8, lr=3e-3, seed=0) > 0
    flow.eval()
    after = float(torch.nn.functional.cross_entropy(late_logits(), ids))
    assert after < 0.1 * before, f"cross-entropy at t = 0.9: {before:.3f} -> {after:.3f}"
    torch.testing.assert_close(flow.decode(late_logits()), chains, msg="the clean chains read back")

    torch.manual_seed(6)
    samples = flow.sample(20)
    assert_legal_chains(samples, widths, [24] * 20)
    torch.manual_seed(6)
    torch.testing.assert_close(flow.sample(20), samples, msg="seeded sampling repeats")

    composer = SequenceComposer(model, flow)
    torch.manual_seed(6)
    x = composer.generate(None, 20, batch_size=1)
    assert x.shape == (1, 20, 2, 24)
    torch.testing.assert_close(x[0], model.decode(samples), msg="the dictionary composes the sampled chains")
    with pytest.raises(ValueError, match="unconditional: pass cond=None"):
        composer.generate(torch.zeros(1, 4))


def test_the_sequence_flow_refuses_chains_of_another_shape_and_bad_settings():
    model = tiling_model()
    flow = ChainSequenceFlow.for_model(model)
    with pytest.raises(ValueError, match=r"chains must be \(B, M, L\) = \(B, 6, 24\)"):
        flow.encode(torch.zeros(2, 5, 24))
    with pytest.raises(ValueError, match="sigma must be > 0 and sample_steps >= 1"):
        ChainSequenceFlow(torch.ones(3), 10, sample_steps=0)
    with pytest.raises(ValueError, match="temperature must be >= 0"):
        flow.sample(2, temperature=-1)


def sequence_model(**kw) -> SFMModel:
    """A conditional tiling model whose flow generates the chain's atom ids (``flow_space="sequence"``)."""
    torch.manual_seed(0)
    model = small_model(placement="tiling", flow_space="sequence", context_token=True, **kw)
    model.dictionary.init_from_segments(batch()[0])
    return model


def test_the_joint_sequence_flow_learns_each_contexts_chain_and_samples_legal_chains():
    """Trained on the tiling's chains of six trajectories, each with its own context, the flow's
    deterministic sample for each context is that trajectory's chain; every sample is a legal chain
    up to its length; the loss reaches the atoms (through ``Psi``) and the flow's network."""
    model = sequence_model()
    x, cond = batch()
    assert model.flow_rows == 9 and model.velocity.head.out_features == 9  # 8 atoms and "none"
    loss, parts = model.loss(x, cond=cond)
    loss.mean().backward()
    for name in (
        "dictionary.atoms",
        "velocity.head.weight",
    ):  # the rest after a step: the head starts at zero
        grad = model.get_parameter(name).grad
        assert grad is not None and grad.abs().sum() > 0, name
    assert torch.isfinite(parts["psi_flow"]).all() and (parts["flow"] > 0).all()

    model.dictionary.requires_grad_(False)  # fixed atoms: fixed chains to learn
    chains = model.infer_placement(x)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    for _ in range(600):
        loss, parts = model.loss(x, cond=cond)
        optimizer.zero_grad()
        loss.mean().backward()
        optimizer.step()
    model.eval()
    deterministic = model.sample_placement(cond, noise=torch.zeros(6, 9, 16))
    torch.testing.assert_close(deterministic, chains, msg="each context's own chain")
    torch.testing.assert_close(model.generate(cond, noise=torch.zeros(6, 9, 16))[:, 0], model.decode(chains))

    widths = model.dictionary.integer_widths().round()
    lengths = torch.tensor([16.0, 11.0, 7.0]).repeat_interleave(2)
    events = model.sample_placement(cond[:3], 2, valid_len=lengths)
    assert_legal_chains(events, widths, lengths.long().tolist())


def test_the_joint_sequence_flow_refuses_what_it_cannot_do_and_prunes():
    with pytest.raises(ValueError, match="it needs placement='tiling'"):
        small_model(flow_space="sequence")
    with pytest.raises(ValueError, match="it needs sampler='euler', self_condition=False, time_tokens=False"):
        small_model(
            placement="tiling", flow_space="sequence", sampler="heun", self_condition=True, time_tokens=True
        )
    with pytest.raises(ValueError, match="flow_space must be one of"):
        small_model(flow_space="slots")
    model = sequence_model()
    _, cond = batch()
    with pytest.raises(ValueError, match="samples the chain itself: leave them unset"):
        model.sample_placement(cond, continuity=1.0)
    with pytest.raises(ValueError, match=r"noise must be \(B \* num_samples, 9, L\)"):
        model.sample_placement(cond, noise=torch.zeros(6, 8, 16))

    keep = model.prune(torch.tensor([5.0, 0, 3, 0, 4, 2, 1, 6]), min_fraction=0.0)
    assert int(keep.sum()) == 6 and model.flow_rows == 7
    with torch.no_grad():  # a non-zero head, so the kept rows' logits are tested
        model.velocity.head.weight.normal_(0, 0.5)
    events = model.sample_placement(cond)
    assert events.shape == (6, 6, 16)
    assert_legal_chains(events, model.dictionary.integer_widths().round(), [16] * 6)


def test_the_joint_sequence_flow_continues_a_known_prefix_chain():
    """``known`` placements with ``known_mask`` over a prefix: the events that start in the prefix
    are the sample's first events, exactly, and the flow continues the chain from where they end."""
    model = sequence_model()
    with torch.no_grad():  # a non-zero head: the free slots are the flow's
        model.velocity.head.weight.normal_(0, 0.5)
    x, cond = batch()
    valid = torch.zeros(6, 16, dtype=torch.bool)
    valid[:, :6] = True
    prefix = model.infer_placement(x, valid)  # the chain of each trajectory's first 6 steps
    mask = (torch.arange(16) < 6)[None, None].expand(6, 1, -1)
    events = model.sample_placement(cond, 3, known=prefix, known_mask=mask)
    assert_legal_chains(events, model.dictionary.integer_widths().round(), [16] * 18)
    for row, chain in zip(events, prefix.repeat_interleave(3, dim=0), strict=True):
        known = chain_order(chain)
        assert chain_order(row)[: len(known)] == known
        torch.testing.assert_close(row * chain, chain, msg="the prefix's events where they were")
    with pytest.raises(ValueError, match=r"known must be \(B, M, L\) = \(B, 8, 16\) placements"):
        model.sample_placement(cond, known=prefix[:, :4], known_mask=mask)
