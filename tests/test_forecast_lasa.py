"""Fitting real LASA handwriting: the loss falls and held-out forecasts beat constant velocity."""

import copy
import math

import pytest
import torch
from torch import Tensor

from lerobot_sfm.data.lasa import load_lasa
from lerobot_sfm.data.windows import make_windows
from lerobot_sfm.demo import medoid
from lerobot_sfm.forecast import PACE_FLOOR, Forecaster, constant_velocity
from lerobot_sfm.frames import pace, rotate_plane
from lerobot_sfm.metrics import ade, fde, min_ade

SHAPES = ["CShape", "GShape", "Sine"]


@pytest.fixture(scope="module")
def lasa_windows():
    data = load_lasa(SHAPES, downsample=10)
    train = [d for demos in data.values() for d in demos[:6]]
    test = [demos[6] for demos in data.values()]
    return make_windows(train, 20, 1)[0], make_windows(test, 20, 4)[0]


def fitted(train, steps=300, seed=0):
    f = Forecaster(
        2, 8, 12, frame="displacement", num_atoms=32, max_atom_len=8, dim=32, depth=1, energy={"sparse": 0.5}
    )
    history = f.fit(train, steps=steps, batch_size=32, seed=seed, progress=False)
    return f, history


def test_lasa_shapes_are_real_demonstrations():
    data = load_lasa(SHAPES)
    assert set(data) == set(SHAPES)
    for demos in data.values():
        assert demos.shape == (7, 2, 100) and torch.isfinite(demos).all()
        assert demos[:, :, -1].abs().max() < 1.0  # LASA demonstrations all end at the origin


def test_fit_lowers_the_loss_and_beats_constant_velocity_on_held_out_demos(lasa_windows):
    train, test = lasa_windows
    f, history = fitted(train)
    first = sum(h["loss"] for h in history[:20]) / 20
    last = sum(h["loss"] for h in history[-20:]) / 20
    assert last < 0.7 * first, (first, last)
    observed, future = test[..., :8], test[..., 8:]
    torch.manual_seed(0)
    samples = f.predict(observed, 10)
    cv = constant_velocity(observed, 12)
    # Best-of-10 (the forecasting convention, min over samples) against the deterministic baseline;
    # the medoid, one real composition per window, must at least end closer than constant velocity.
    assert float(min_ade(samples, future).mean()) < float(ade(cv, future).mean())
    assert float(fde(medoid(samples), future).mean()) < float(fde(cv, future).mean())


def test_same_seed_same_model_and_forecasts(lasa_windows):
    train, test = lasa_windows
    outs = []
    for _ in range(2):
        torch.manual_seed(0)
        f, history = fitted(train[:256], steps=5)
        torch.manual_seed(1)
        outs.append((history[-1]["loss"], f.predict(test[:4, :, :8], 2)))
    assert outs[0][0] == outs[1][0] and torch.equal(outs[0][1], outs[1][1])


def test_bad_windows_raise_value_errors(lasa_windows):
    train, _ = lasa_windows
    f = Forecaster(2, 8, 12)
    with pytest.raises(ValueError, match=r"must be \(N, 2, 20\)"):
        f.fit(train[..., :15], steps=1)
    bad = train[:8].clone()
    bad[3, 0, 5] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        f.fit(bad, steps=1)
    with pytest.raises(ValueError, match="not fitted"):
        f.predict(train[:2, :, :8])


@pytest.mark.parametrize(
    "augment", [dict(rotate=True), dict(speed_range=(0.5, 2.0)), dict(rotate=True, speed_range=(0.5, 2.0))]
)
def test_augmentations_train_on_transformed_windows_with_their_own_context(
    lasa_windows, monkeypatch, augment
):
    train, _ = lasa_windows

    def training_batches(**options) -> list[tuple]:
        f = Forecaster(2, 8, 12, num_atoms=8, max_atom_len=4, dim=16, depth=1)
        batches, loss = [], f.model.loss
        monkeypatch.setattr(f.model, "loss", lambda y, v, c: batches.append((y, c)) or loss(y, v, c))
        f.fit(train, steps=2, batch_size=8, progress=False, **options)
        return batches

    low, high = augment.get("speed_range", (1.0, 1.0))
    for (y, _), (y_aug, c_aug) in zip(training_batches(), training_batches(**augment), strict=True):
        # the same windows (same draws), each scaled by one factor in [low, high] and/or turned
        moving = y.norm(dim=1) > 1e-4  # (B, T) steps with a direction
        ratio = torch.where(moving, y_aug.norm(dim=1) / y.norm(dim=1).clamp(min=1e-4), torch.nan)
        factor = ratio.nanmean(1)
        torch.testing.assert_close(ratio[moving], factor[:, None].expand_as(ratio)[moving])
        assert bool(((factor >= low * 0.999) & (factor <= high * 1.001)).all())
        if "speed_range" in augment:
            assert float(factor.max() - factor.min()) > 0.05  # the factors differ between windows
        unscaled = y_aug / factor[:, None, None]
        if augment.get("rotate"):
            assert not torch.allclose(unscaled, y, atol=1e-4)
        else:
            torch.testing.assert_close(unscaled, y)
        prefix = y_aug[..., :8] * (torch.arange(8) > 0)  # displacement step 0 has no predecessor
        torch.testing.assert_close(c_aug, prefix.flatten(1))  # the context is the transformed prefix
    with pytest.raises(ValueError, match="at least 2 coordinates"):
        Forecaster(1, 8, 12).fit(train[:, :1], steps=1, rotate=True)
    with pytest.raises(ValueError, match="0 < low <= high"):
        Forecaster(2, 8, 12).fit(train, steps=1, speed_range=(2.0, 0.5))


def test_composition_errors_score_each_windows_own_composition_in_chunks(lasa_windows):
    train, test = lasa_windows
    f = Forecaster(2, 8, 12, num_atoms=8, max_atom_len=4, dim=16, depth=1)
    f.fit(train, steps=3, batch_size=8, progress=False)
    composed, _ = f.reconstruct(test)
    a, e = f.composition_errors(test, chunk=3)  # several chunks, the last one short
    torch.testing.assert_close(a, ade(composed[..., 8:], test[..., 8:]))
    torch.testing.assert_close(e, fde(composed[..., 8:], test[..., 8:]))
    with pytest.raises(ValueError, match="primitive dictionary"):
        Forecaster(2, 8, 12, method="dense", dim=16, depth=1).composition_errors(test)


def tiny_fitted(train, method, **frames):
    """A tiny forecaster of ``method`` in the given frames, fitted for 3 steps (frame tests)."""
    sizes = dict(num_atoms=8, max_atom_len=4) if method == "sfm" else {}
    f = Forecaster(2, 8, 12, method=method, dim=16, depth=1, **frames, **sizes)
    f.fit(train, steps=3, batch_size=8, progress=False)
    return f


@pytest.mark.parametrize("method", ["sfm", "dense"])
def test_heading_frame_forecasts_turn_with_the_observed_prefix(lasa_windows, tmp_path, method):
    train, test = lasa_windows
    f = tiny_fitted(train, method, heading=True)
    y, _, context = f.encode(test[:4])
    motion = y[:, :, 1:8].sum(-1)  # displacement frame: x_anchor - x_first
    assert bool((motion[:, 0] > 0).all()) and float(motion[:, 1].abs().max()) < 1e-4  # along the first axis
    # the whole window turned about its anchor: the same model frame, the same forecasts turned
    angle = torch.tensor([0.3, 1.7, -2.4, 3.0])
    anchor = test[:4, :, 7:8]
    turned = rotate_plane(test[:4] - anchor, angle) + anchor
    torch.testing.assert_close(f.encode(turned)[2], context, atol=1e-4, rtol=1e-4)
    plain = f.predict(test[:4, :, :8], 3, deterministic=True)
    again = f.predict(turned[..., :8], 3, deterministic=True)
    expected = rotate_plane((plain - anchor[:, None]).flatten(0, 1), angle.repeat_interleave(3))
    torch.testing.assert_close(again - anchor[:, None], expected.reshape(plain.shape), atol=1e-4, rtol=1e-4)
    f.save(tmp_path / "f.pt")
    loaded, _ = Forecaster.load(tmp_path / "f.pt")
    assert loaded.heading
    torch.testing.assert_close(loaded.predict(turned[..., :8], 3, deterministic=True), again)
    with pytest.raises(ValueError, match="use one of the two"):
        f.fit(train, steps=1, progress=False, rotate=True)
    with pytest.raises(ValueError, match="needs 2"):
        Forecaster(1, 8, 12, heading=True)


@pytest.mark.parametrize("method", ["sfm", "dense"])
def test_pace_frame_forecasts_scale_with_the_observed_speed(lasa_windows, tmp_path, method):
    train, test = lasa_windows
    sizes = dict(num_atoms=8, max_atom_len=4) if method == "sfm" else {}
    f = tiny_fitted(train, method, pace=True)
    torch.testing.assert_close(f.pace_ref, float(pace(train[..., :8]).mean()))
    fast = test[pace(test[..., :8]) >= f.pace_ref][:4]  # scaled by 1.5 or 0.5, still above the floor
    assert len(fast) == 4
    y, _, context = f.encode(fast)
    steps = y[:, :, 1:8].norm(dim=1).mean(-1) * f.scale  # displacement frame: the observed steps
    torch.testing.assert_close(steps, torch.full_like(steps, f.pace_ref))
    plain = f.predict(fast[..., :8], 3, deterministic=True)
    anchor = fast[..., 7:8]
    for factor in (1.5, 0.5):  # the same path walked faster or slower: the same model frame
        scaled = (fast - anchor) * factor + anchor
        torch.testing.assert_close(f.encode(scaled)[2], context, atol=1e-4, rtol=1e-4)
        again = f.predict(scaled[..., :8], 3, deterministic=True)
        torch.testing.assert_close(
            again - anchor[:, None], (plain - anchor[:, None]) * factor, atol=1e-4, rtol=1e-4
        )
    still = fast.clone()
    still[..., :8] = anchor  # a walker standing still: scaled at the floor, not blown up
    torch.testing.assert_close(f.canonical(still[..., :8])[1], torch.full((4,), PACE_FLOOR))
    f.save(tmp_path / "f.pt")
    loaded, _ = Forecaster.load(tmp_path / "f.pt")
    assert loaded.pace and loaded.pace_ref == f.pace_ref and loaded.pace_floor == PACE_FLOOR
    torch.testing.assert_close(loaded.predict(fast[..., :8], 3, deterministic=True), plain)
    ceiling = Forecaster(2, 8, 12, method=method, pace=True, pace_floor=1.0, dim=16, depth=1, **sizes)
    ceiling.pace_ref = f.pace_ref  # only the windows faster than the training mean are scaled
    torch.testing.assert_close(ceiling.canonical(still[..., :8])[1], torch.ones(4))
    with pytest.raises(ValueError, match="pace_floor must be > 0"):
        Forecaster(2, 8, 12, pace=True, pace_floor=0.0)
    with pytest.raises(ValueError, match="use one of the two"):
        f.fit(train, steps=1, progress=False, speed_range=(0.5, 2.0))
    with pytest.raises(ValueError, match="reference pace is unknown"):
        Forecaster(2, 8, 12, pace=True, scale=1.0, **sizes, dim=16, depth=1).predict(fast[..., :8], 1)


@pytest.mark.parametrize("method", ["sfm", "dense"])
def test_saved_forecaster_loads_back_with_the_same_forecasts(lasa_windows, tmp_path, method):
    train, test = lasa_windows
    sizes = dict(num_atoms=8, max_atom_len=4) if method == "sfm" else {}
    f = Forecaster(2, 8, 12, frame="position", method=method, dim=16, depth=1, **sizes)
    with pytest.raises(ValueError, match="not fitted"):
        f.save(tmp_path / "early.pt")
    f.fit(train[:64], steps=3, batch_size=8, progress=False)
    f.save(tmp_path / "f.pt", note={"steps": 3})
    g, extra = Forecaster.load(tmp_path / "f.pt")
    assert extra == {"note": {"steps": 3}} and (g.method, g.frame, g.scale) == (method, "position", f.scale)
    assert g.config == f.config
    forecasts = []
    for model in (f, g):
        torch.manual_seed(3)
        forecasts.append(model.predict(test[:4, :, :8], 2))
    assert torch.equal(*forecasts)
    data = (tmp_path / "f.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated"):
        Forecaster.load(tmp_path / "cut.pt")


def test_a_diverged_fit_trains_again_at_half_the_rate_from_the_same_start(lasa_windows, monkeypatch):
    """fit(retries=1): a run whose loss ends far above its best is trained again at half the rate, and
    the retry is exactly the run a fresh forecaster makes at that rate."""
    import lerobot_sfm.forecast as forecast

    train = lasa_windows[0]
    real_fit, rates = forecast.fit, []

    def first_run_rises(module, loss_fn, steps, **options):  # the first of each forecaster's runs
        rates.append(options["lr"])
        first = len(rates) in (1, 3)

        def loss(step):  # a constant added late: the same gradients, a loss that ends far above its best
            value, parts = loss_fn(step)
            return value + (10.0 if first and step >= steps // 2 else 0.0), parts

        return real_fit(module, loss, steps, **options)

    def forecaster():
        torch.manual_seed(0)
        return Forecaster(2, 8, 12, dim=16, depth=1, num_atoms=8, max_atom_len=4)

    monkeypatch.setattr(forecast, "fit", first_run_rises)
    retried = forecaster()
    with pytest.warns(
        RuntimeWarning, match=r"sfm: the training loss rose .* again from the same start at lr 0\.005"
    ):
        history = retried.fit(train, steps=200, batch_size=8, lr=0.01, progress=False, retries=1)
    assert rates == [0.01, 0.005] and max(row["lr"] for row in history) == 0.005
    with pytest.warns(RuntimeWarning, match=r"lower learning rate \(now 0\.01\)"):  # no retries: a warning
        forecaster().fit(train, steps=200, batch_size=8, lr=0.01, progress=False)
    assert rates == [0.01, 0.005, 0.01]
    monkeypatch.undo()
    fresh = forecaster()
    fresh.fit(train, steps=200, batch_size=8, lr=0.005, progress=False)
    for (name, a), b in zip(
        retried.model.state_dict().items(), fresh.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="retries must be >= 0"):
        fresh.fit(train, steps=3, progress=False, retries=-1)


def around(windows: Tensor, k: int = 3, seed: int = 0) -> Tensor:
    """``(N, k, 2, 8)`` made-up neighbours of each window: its own prefix shifted by a few metres
    (so they walk beside it), the last slot absent at the first steps."""
    g = torch.Generator().manual_seed(seed)
    shift = torch.randn(len(windows), k, 2, 1, generator=g)
    nb = windows[:, None, :, :8] + shift
    nb[:, -1, :, :3] = float("nan")
    return nb


@pytest.mark.parametrize("method", ["sfm", "dense"])
def test_neighbours_enter_the_context_in_the_windows_frame(lasa_windows, tmp_path, method):
    train, test = lasa_windows
    sizes = dict(num_atoms=8, max_atom_len=4) if method == "sfm" else {}
    f = Forecaster(2, 8, 12, method=method, dim=16, depth=1, heading=True, neighbours=3, **sizes)
    assert f.config.cond_dim == 2 * 8 + 3 * 3 * 8  # the prefix, then each neighbour's positions and presence
    f.fit(train, steps=3, batch_size=8, progress=False, rotate=False, neighbours=around(train))
    assert f.neighbour_scale > 0
    nb = around(test[:4], seed=1)
    _, _, context = f.encode(test[:4], nb)
    own, rest = context[:, :16], context[:, 16:]
    torch.testing.assert_close(own, f.encode(test[:4], nb[:, :0])[2][:, :16])
    present = rest[:, 3 * 2 * 8 :].view(4, 3, 8)
    assert bool(present[:, :2].all()) and not bool(present[:, 2, :3].any()) and bool(present[:, 2, 3:].all())
    # a window and its neighbours turned about its anchor: the same context (heading frame)
    angle = torch.tensor([0.3, 1.7, -2.4, 3.0])
    anchor = test[:4, :, 7:8]
    turned = rotate_plane(test[:4] - anchor, angle) + anchor
    nb_turned = rotate_plane((nb - anchor[:, None]).flatten(0, 1), angle.repeat_interleave(3)).view(nb.shape)
    nb_turned = nb_turned + anchor[:, None]
    torch.testing.assert_close(f.encode(turned, nb_turned)[2], context, atol=1e-4, rtol=1e-4)
    # fewer neighbours given than the context holds: the rest are absent, not an error
    fewer = f.encode(test[:4], nb[:, :2])[2]
    torch.testing.assert_close(fewer[:, : 16 + 2 * 2 * 8], context[:, : 16 + 2 * 2 * 8])
    assert not bool(fewer[:, -8:].any())
    # the saved forecaster reads them the same way
    plain = f.predict(test[:4, :, :8], 2, deterministic=True, neighbours=nb)
    f.save(tmp_path / "f.pt")
    loaded, _ = Forecaster.load(tmp_path / "f.pt")
    assert loaded.neighbours == 3 and loaded.neighbour_scale == f.neighbour_scale
    torch.testing.assert_close(loaded.predict(test[:4, :, :8], 2, deterministic=True, neighbours=nb), plain)
    with pytest.raises(ValueError, match="reads 3 neighbours per window: pass neighbours"):
        f.predict(test[:4, :, :8])
    with pytest.raises(ValueError, match=r"neighbours must be \(N, K, C, T_obs\) = \(4, K, 2, 8\)"):
        f.predict(test[:4, :, :8], neighbours=nb[:, :, :, :5])
    with pytest.raises(ValueError, match="mark an absent agent with NaN"):
        f.predict(test[:4, :, :8], neighbours=nb.nan_to_num(posinf=0.0, nan=float("inf")))
    with pytest.raises(ValueError, match="neighbours must be an integer >= 0"):
        Forecaster(2, 8, 12, neighbours=-1)
    with pytest.raises(ValueError, match="reads no neighbours"):
        tiny_fitted(train, method).predict(test[:4, :, :8], neighbours=nb)


def test_a_forecaster_with_neighbours_learns_what_only_they_tell():
    """Walkers who stand still, then walk towards their nearest neighbour: the prefix says nothing of
    the direction, the neighbours say all of it."""
    g = torch.Generator().manual_seed(0)
    n = 512
    heading = torch.rand(n, generator=g) * 2 * torch.pi
    towards = torch.stack([heading.cos(), heading.sin()], 1)  # (N, 2)
    steps = torch.cat([torch.zeros(8), 0.2 * torch.arange(1, 13)])
    windows = towards[:, :, None] * steps + 0.01 * torch.randn(n, 2, 20, generator=g)
    neighbours = (2.0 * towards)[:, None, :, None].expand(-1, 1, -1, 8).clone()
    errors = {}
    for k in (0, 1):
        torch.manual_seed(0)
        f = Forecaster(2, 8, 12, method="dense", dim=32, depth=1, neighbours=k)
        train, test = slice(0, 448), slice(448, None)
        given = (lambda part: neighbours[part]) if k else (lambda part: None)
        f.fit(windows[train], steps=300, batch_size=64, progress=False, neighbours=given(train))
        guess = f.predict(windows[test, :, :8], 1, deterministic=True, neighbours=given(test))
        errors[k] = float(fde(guess[:, 0], windows[test, :, 8:]).mean())
    assert errors[1] < 0.5 * errors[0], errors  # with no neighbours the direction is a guess


def tuned_on_best_of_4(f: Forecaster, train: Tensor, test: Tensor, steps: int, **options) -> tuple:
    """``(before, after, history)``: the held-out minADE of 4 draws (2 Euler steps, a fixed seed) before
    and after ``tune_best_of`` with ``options``."""

    def held_out() -> float:
        torch.manual_seed(1)
        return float(min_ade(f.predict(test[..., :8], 4), test[..., 8:]).mean())

    f.config.sample_steps = 2
    before = held_out()
    history = f.tune_best_of(
        train, steps=steps, k=4, batch_size=32, lr=1e-3, sample_steps=2, progress=False, **options
    )
    return before, held_out(), history


@pytest.mark.parametrize("fixed_noise", [False, True])
def test_best_of_k_tuning_lowers_the_held_out_best_of_k_error(lasa_windows, tmp_path, fixed_noise):
    """The sampler trained on its own best of 4 draws (``tune_best_of``) forecasts held-out LASA demos
    better by that metric than the flow-matching fit it starts from, and keeps its tuned step count
    (and, with ``fixed_noise``, its source draws)."""
    train, test = lasa_windows
    torch.manual_seed(0)
    f = Forecaster(2, 8, 12, method="dense", dim=32, depth=1, sample_steps=10)
    f.fit(train, steps=150, batch_size=32, progress=False)
    before, after, history = tuned_on_best_of_4(f, train, test, 150, fixed_noise=fixed_noise)
    assert set(history[0]) >= {"loss", "min_ade", "min_fde"}
    assert after < 0.8 * before, (before, after)
    f.save(tmp_path / "tuned.pt")
    loaded = Forecaster.load(tmp_path / "tuned.pt")[0]
    assert loaded.config.sample_steps == 2
    if fixed_noise:
        torch.manual_seed(2)  # another seed: the fixed draws do not read it
        torch.testing.assert_close(loaded.predict(test[..., :8], 4), f.predict(test[..., :8], 4))


@pytest.mark.parametrize("flow_space", ["placement", "sequence"])
def test_coupling_tunes_sfms_tiling_flows_with_no_gradient_through_the_samples(lasa_windows, flow_space):
    """``tune_best_of(pull="coupling")`` trains the flow from each window's winning source draw to its
    own future: it tunes a tiling placement flow (whose chain, a search, passes no gradient) and a
    sequence flow alike, lowers the held-out best of 4 and leaves the dictionary as fitted."""
    train, test = lasa_windows
    torch.manual_seed(0)
    f = Forecaster(
        2, 8, 12, dim=32, depth=1, num_atoms=16, max_atom_len=8, placement="tiling", flow_space=flow_space
    )
    f.fit(train, steps=150, batch_size=32, progress=False)
    atoms = {k: v.clone() for k, v in f.model.dictionary.state_dict().items()}
    before, after, history = tuned_on_best_of_4(f, train, test, 100, pull="coupling")
    assert set(history[0]) >= {"loss", "flow", "min_ade", "min_fde"}  # the fit's terms, and the best of 4
    assert after < 0.85 * before, (before, after)
    for k, v in f.model.dictionary.state_dict().items():
        assert torch.equal(v, atoms[k]), k
    with pytest.raises(ValueError, match="unknown pull 'nearest'"):
        f.tune_best_of(train, steps=1, pull="nearest")
    with pytest.raises(ValueError, match="targets and sequence_gradient do not apply"):
        f.tune_best_of(train, steps=1, pull="coupling", targets=lambda w: w[:, None, :, 8:])


@pytest.mark.parametrize("method", ["sfm", "dense"])
def test_a_loss_with_given_source_draws_trains_from_them(lasa_windows, method):
    """``model.loss(noise=Z_0)`` uses the draws given (the same draws give the same loss under the same
    seed, other draws another), and a draw of the wrong shape is refused."""
    train, _ = lasa_windows
    f = tiny_fitted(train, method)
    y, valid, cond = f.encode(train[:4])
    shape = (4, f.source_rows, 20)

    def loss(noise: Tensor) -> Tensor:
        torch.manual_seed(0)
        return f.model.loss(y, valid, cond, noise=noise)[0]

    z0, other = torch.randn(shape), torch.randn(shape)
    torch.testing.assert_close(loss(z0), loss(z0.clone()))
    assert not torch.allclose(loss(z0), loss(other))
    with pytest.raises(ValueError, match="noise must be one source draw per trajectory"):
        loss(z0[:, :, :5])


@pytest.mark.parametrize("flow_space", ["placement", "sequence"])
def test_sfm_started_near_the_end_from_guessed_futures_gives_their_composition(lasa_windows, flow_space):
    """``predict(init=futures, init_time)`` enters each guess as the chain of atoms that says its whole
    window: from near the end of the path a barely trained flow keeps that chain, so the forecasts
    are the guesses' own compositions (``reconstruct``), one per sample, in order."""
    train, test = lasa_windows
    f = tiny_fitted(train, "sfm", placement="tiling", flow_space=flow_space)
    observed, guesses = test[:3, :, :8], test[3:9, :, 8:].reshape(3, 2, 2, 12)
    windows = torch.cat([observed[:, None].expand(-1, 2, -1, -1), guesses], -1).flatten(0, 1)
    composed = f.reconstruct(windows)[0][..., 8:].view(3, 2, 2, 12)
    seeded = f.predict(observed, 2, init=guesses, init_time=0.99, temperature=0.0)
    torch.testing.assert_close(seeded, composed)
    assert not torch.allclose(seeded, f.predict(observed, 2, temperature=0.0))  # the guess did it
    with pytest.raises(ValueError, match=r"init must be \(B, num_samples, C, T_pred\) = \(3, S, 2, 12\)"):
        f.predict(observed, 2, init=guesses[..., :11], init_time=0.5)


def test_dense_started_from_guessed_futures_keeps_more_of_them_the_later_it_starts(lasa_windows):
    """A fitted dense flow started at ``init_time`` from each window's own future lands nearer it than
    from noise, and nearer the later it starts; a NaN guess is refused before any sampling."""
    train, test = lasa_windows
    torch.manual_seed(0)
    f = Forecaster(2, 8, 12, method="dense", dim=32, depth=1)
    f.fit(train, steps=300, batch_size=32, seed=0, progress=False)
    observed, future = test[..., :8], test[..., 8:]
    guesses = future[:, None].expand(-1, 4, -1, -1)
    miss = {}
    for t0 in (0.0, 0.5, 0.9):
        torch.manual_seed(0)
        init = dict(init=guesses, init_time=t0) if t0 else {}
        miss[t0] = float(min_ade(f.predict(observed, 4, **init), future).mean())
    assert miss[0.9] < miss[0.5] < miss[0.0], miss
    assert miss[0.9] < 0.3 * miss[0.0], miss
    with pytest.raises(ValueError, match="init holds NaN"):
        f.predict(observed[:1], 4, init=guesses[:1].clone().fill_(float("nan")), init_time=0.5)


@pytest.mark.parametrize("method", ["sfm", "dense"])
def test_fixed_source_draws_start_every_window_and_scale_with_the_temperature(lasa_windows, method):
    """After ``tune_best_of(fixed_noise=True)`` every window's samples start from the same k draws:
    the forecasts no longer depend on the random state, fewer samples are the first of them, zero
    temperature collapses them all onto the deterministic forecast, and more than k is refused."""
    train, test = lasa_windows
    f = tiny_fitted(train, method)
    assert f.noise_bank is None
    f.tune_best_of(train, steps=2, k=3, batch_size=4, sample_steps=2, fixed_noise=True, progress=False)
    assert f.noise_bank.shape == (3, 8 if method == "sfm" else 2, 20)  # sfm's rows: its 8 atoms
    observed = test[:5, :, :8]
    torch.manual_seed(0)
    three = f.predict(observed, 3)
    torch.manual_seed(1)
    torch.testing.assert_close(f.predict(observed, 3), three)
    torch.testing.assert_close(f.predict(observed, 2), three[:, :2])
    assert not torch.allclose(three[:, 0], three[:, 1])  # three draws, not one three times
    torch.testing.assert_close(
        f.predict(observed, 3, temperature=0.0),
        f.predict(observed, 1, deterministic=True).expand(-1, 3, -1, -1),
    )
    with pytest.raises(ValueError, match="at most 3 samples"):
        f.predict(observed, 4)


def test_best_of_k_tuning_keeps_sfms_dictionary_and_checks_its_input(lasa_windows):
    train, test = lasa_windows
    # a placement flow learns through its thresholded events, a sequence flow through its slots' softmax
    # (its slots read one by one, or as the chain's expected onsets)
    # (the coupling pull trains the fit's own objective, whose placement term would move the encoder)
    sequence = {"placement": "tiling", "flow_space": "sequence"}
    runs = (  # the last, a sequence flow, is the one the checks below refuse options to
        ({}, None, "coupling"),
        ({}, None, "gradient"),
        (sequence, None, "gradient"),
        (sequence, "chain", "gradient"),
    )
    for space, gradient, pull in runs:
        f = tiny_fitted(train, "sfm", residual=True, **space)
        atoms = {k: v.clone() for k, v in f.model.dictionary.state_dict().items()}
        encoder = None if f.model.placement is None else copy.deepcopy(f.model.placement.state_dict())
        flow = f.model.velocity.head.weight.clone()
        f.tune_best_of(
            train,
            steps=3,
            k=3,
            batch_size=4,
            lr=1e-2,
            sample_steps=2,
            rotate=True,
            progress=False,
            sequence_gradient=gradient,
            pull=pull,
        )
        assert f.config.sequence_gradient == (gradient or "slots")  # kept, as sample_steps is
        for k, v in f.model.dictionary.state_dict().items():
            assert torch.equal(v, atoms[k]), k  # every forecast is still a composition of the fitted atoms
        for k, v in (encoder or {}).items():
            assert torch.equal(f.model.placement.state_dict()[k], v), k  # and says the futures as fitted
        assert all(p.requires_grad for p in f.model.dictionary.parameters())  # given back for fit()
        assert not torch.equal(f.model.velocity.head.weight, flow), (
            space
        )  # the flow learned through the events
    with pytest.raises(ValueError, match="k must be >= 2"):
        f.tune_best_of(train, steps=1, k=1)
    with pytest.raises(ValueError, match="call fit"):
        Forecaster(2, 8, 12, method="dense", dim=16, depth=1).tune_best_of(train, steps=1)
    with pytest.raises(ValueError, match="reads no neighbours"):
        f.tune_best_of(train, steps=1, neighbours=around(train))
    with pytest.raises(ValueError, match="must be one of"):
        f.tune_best_of(train, steps=1, sequence_gradient="onsets")
    with pytest.raises(ValueError, match="leave it unset"):  # a placement flow has no slots
        tiny_fitted(train, "sfm").tune_best_of(train, steps=1, sequence_gradient="chain")
    tiling = Forecaster(2, 8, 12, placement="tiling", dim=16, depth=1)  # its chain is a search: no gradient
    with pytest.raises(ValueError, match="passes none: tune it with pull='coupling'"):
        tiling.tune_best_of(train, steps=1)


def test_best_of_k_tuning_per_pace_weighs_each_miss_by_the_walkers_own_pace(lasa_windows):
    """With ``per_pace`` a window's best-of-k miss is its miss in metres over its pace factor: the same
    first draws (same seed, one window a step), the distance divided by what the frame divides it by."""
    train, _ = lasa_windows
    first = {}
    for per_pace in (False, True):
        torch.manual_seed(0)  # the same initial weights both times
        f = tiny_fitted(train, "dense", pace=True)
        history = f.tune_best_of(
            train, steps=1, k=3, batch_size=1, sample_steps=2, per_pace=per_pace, progress=False
        )
        first[per_pace] = history[0]["min_ade"]
    # tune_best_of's first batch, and that window's pace factor (not 1, or the check says nothing)
    idx = torch.randint(len(train), (1,), generator=torch.Generator().manual_seed(1))
    factor = float(f.canonical(train[idx, :, :8])[1])
    assert factor != pytest.approx(1.0, abs=0.05)
    assert first[True] == pytest.approx(first[False] / factor, rel=1e-5)
    with pytest.raises(ValueError, match="pace=True"):
        tiny_fitted(train, "dense").tune_best_of(train, steps=1, per_pace=True)


def test_best_of_k_tuning_turns_the_neighbours_with_their_window(lasa_windows):
    """``rotate`` turns each window and its neighbours about the window's anchor by one angle: in the
    heading frame the context the sampler sees is then the unturned window's."""
    train, _ = lasa_windows
    nb = around(train)
    f = Forecaster(2, 8, 12, method="dense", dim=16, depth=1, heading=True, neighbours=3)
    f.fit(train, steps=3, batch_size=8, progress=False, neighbours=nb)
    seen, draw = [], f.draw
    f.draw = lambda observed, k, neighbours=None, grad=False: (
        seen.append((observed, neighbours)) or draw(observed, k, neighbours=neighbours, grad=grad)
    )
    f.tune_best_of(train, steps=1, k=2, batch_size=4, rotate=True, neighbours=nb, progress=False)
    idx = torch.randint(len(train), (4,), generator=torch.Generator().manual_seed(1))  # its first batch
    turned, turned_nb = seen[0]
    assert not torch.allclose(turned, train[idx, :, :8], atol=1e-3)

    def context(observed, neighbours):
        return f.encode(torch.cat([observed, observed[..., -1:].expand(-1, -1, 12)], -1), neighbours)[2]

    torch.testing.assert_close(
        context(turned, turned_nb), context(train[idx, :, :8], nb[idx]), atol=1e-4, rtol=1e-4
    )
    with pytest.raises(ValueError, match="one row per training window"):
        f.tune_best_of(train, steps=1, neighbours=nb[:5])


def test_best_of_k_tuning_towards_targets_averages_the_nearest_draw_over_them(lasa_windows):
    """``targets``: with each window's own future as its one target the tuning is the default one,
    step for step; with J targets a step's loss is the mean over them of the nearest draw's ADE +
    FDE (recomputed from the draws the step made), the targets turned with their window."""
    train, _ = lasa_windows
    losses = {}
    for name, targets in (("default", None), ("own future", lambda w: w[:, None, :, 8:])):
        torch.manual_seed(0)
        f = tiny_fitted(train, "dense")
        history = f.tune_best_of(
            train, steps=3, k=3, batch_size=4, sample_steps=2, progress=False, targets=targets
        )
        losses[name] = [r["loss"] for r in history]
    assert losses["default"] == losses["own future"]
    offset = torch.tensor([1.0, -2.0])[:, None]

    def targets(w):  # (B, 2, C, T_pred): each window's future, and the future moved
        return torch.stack([w[..., 8:], w[..., 8:] + offset], 1)

    torch.manual_seed(0)
    f = tiny_fitted(train, "dense")
    drawn, draw = [], f.draw

    def recording_draw(observed, k, neighbours=None, grad=False):
        drawn.append(draw(observed, k, neighbours=neighbours, grad=grad))
        return drawn[-1]

    f.draw = recording_draw
    history = f.tune_best_of(
        train, steps=1, k=3, batch_size=4, sample_steps=2, rotate=True, progress=False, targets=targets
    )
    idx = torch.randint(len(train), (4,), generator=torch.Generator().manual_seed(1))  # its first batch
    turn = torch.rand(4, generator=torch.Generator().manual_seed(2)) * 2 * math.pi  # and its turns
    anchor = train[idx, :, 7:8]
    turned = rotate_plane((targets(train[idx]) - anchor[:, None]).flatten(0, 1), turn.repeat_interleave(2))
    truth = turned.view(4, 2, 2, 12) + anchor[:, None]
    dist = (drawn[0].detach()[:, :, None] - truth[:, None]).norm(dim=3)  # (B, K, J, T_pred)
    expected = dist.mean(-1).amin(1).mean(-1) + dist[..., -1].amin(1).mean(-1)
    assert history[0]["loss"] == pytest.approx(float(expected.mean()), rel=1e-5)
    with pytest.raises(ValueError, match=r"targets must map 1 windows to \(1, J, 2, 12\)"):
        f.tune_best_of(train, steps=1, targets=lambda w: targets(w)[..., :5])
    with pytest.raises(ValueError, match="targets holds NaN"):
        f.tune_best_of(train, steps=1, targets=lambda w: targets(w) * float("nan"))
