"""The shared training loop: it says when a run has diverged, and it can keep a moving average."""

import warnings

import pytest
import torch
from torch import nn

from lerobot_sfm.train import DIVERGED, ema_decay_at, fit, loss_rise


def test_loss_rise_compares_the_last_window_with_the_best_one():
    history = [{"loss": v} for v in [4.0, 3.0, 1.0, 1.0, 2.0, 5.0, 5.0]]
    last, best, best_end = loss_rise(history, window=2)
    assert (last, best, best_end) == (5.0, 1.0, 3)
    assert loss_rise(history, window=50) == (3.0, 3.0, 6)  # the window shrinks to the history


def fit_curve(rises: bool, steps: int = 200) -> list[dict[str, float]]:
    weight = nn.Parameter(torch.tensor([2.0]))
    module = nn.ParameterList([weight])

    def loss_fn(step: int):
        # a quadratic the optimiser drives down; a run that "diverges" has a constant added late
        jump = 10.0 if rises and step >= steps // 2 else 0.0
        return weight.pow(2) + 0.1 + jump, {}

    return fit(module, loss_fn, steps, lr=0.05, progress=False, desc="curve")


def test_fit_warns_when_the_loss_ends_far_above_its_best():
    with pytest.warns(
        RuntimeWarning, match=r"curve: the training loss rose .* lower learning rate \(now 0.05\)"
    ):
        history = fit_curve(rises=True)
    last, best, _ = loss_rise(history)
    assert last > DIVERGED * best
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a run that settles says nothing
        history = fit_curve(rises=False)
    assert history[-1]["loss"] < history[0]["loss"]


def test_fit_with_ema_ends_holding_the_moving_average_of_its_steps_weights():
    def run(ema_decay: float) -> tuple[list[float], float]:
        torch.manual_seed(0)
        module = nn.Linear(1, 1, bias=False)
        seen = []  # the weights each step starts from: after step k-1's update

        def loss_fn(step: int):
            seen.append(module.weight.item())
            return (module.weight - torch.tensor(float(step % 3))).pow(2).reshape(1), {}

        fit(module, loss_fn, 12, lr=0.1, progress=False, ema_decay=ema_decay)
        return seen, module.weight.item()

    seen, last = run(0.0)
    after = [*seen[1:], last]  # the weights after each of the 12 steps
    average = after[0]  # the first update copies (decay 0)
    for step, weight in enumerate(after[1:], start=1):
        decay = ema_decay_at(step, 0.9)
        average = decay * average + (1 - decay) * weight
    seen_ema, held = run(0.9)
    assert seen_ema == seen, "the average does not change what is trained"
    assert held == pytest.approx(average, abs=1e-6) and held != pytest.approx(last, abs=1e-3)
    with pytest.raises(ValueError, match=r"decay must be in \[0, 1\)"):
        fit(nn.Linear(1, 1), lambda step: (torch.zeros(1), {}), 2, progress=False, ema_decay=1.0)
