"""The shared training loop: it says when a run has diverged."""

import warnings

import pytest
import torch
from torch import nn

from lerobot_sfm.train import DIVERGED, fit, loss_rise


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
