"""Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023, Algorithm 2).

A chunk is predicted at every control step and each step's action is the weighted mean of every
earlier chunk's prediction for that step: ``w_i = exp(-coeff * i)``, ``i = 0`` the oldest chunk
still covering it (``coeff > 0`` favours the older plans, ``0`` weighs all alike, ``< 0`` the newer),
as LeRobot's ACT defines ``temporal_ensemble_coeff``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


class TemporalEnsemble:
    """Online weighted mean over the chunks that cover each step; :meth:`update` once per step."""

    def __init__(self, coeff: float) -> None:
        if not math.isfinite(coeff):
            raise ValueError(f"the temporal ensemble coefficient must be a finite number, got {coeff}")
        # Each step the sums so far are scaled by exp(coeff) and the new chunk enters with weight 1, so
        # a chunk of age a weighs exp(coeff * a) against the newest: ACT's weights up to a common factor,
        # which the mean divides out. Bounded by exp(|coeff| * chunk_size): no under- or overflow.
        self.growth = math.exp(coeff)
        self.reset()

    def reset(self) -> None:
        """Forget every chunk (an episode starts)."""
        self.sums: Tensor | None = None  # (B, T, A): weighted sum of the predictions for step now + j
        self.weights: Tensor | None = None  # (B, T, 1): their total weight

    def update(self, chunk: Tensor) -> Tensor:
        """``(B, A)``: this step's ensembled action, given ``chunk`` ``(B, T, A)`` predicted now."""
        if chunk.dim() != 3:
            raise ValueError(f"a chunk must be (B, T, A), got {tuple(chunk.shape)}")
        if self.sums is None or self.sums.shape != chunk.shape:
            self.sums = torch.zeros_like(chunk)  # a new batch (or chunk) shape: a new episode
            self.weights = chunk.new_zeros(*chunk.shape[:2], 1)
        self.sums = self.sums * self.growth + chunk
        self.weights = self.weights * self.growth + 1
        action = self.sums[:, 0] / self.weights[:, 0]
        # step 0 is done: every prediction moves one step nearer, the last step is not covered yet
        self.sums = torch.cat([self.sums[:, 1:], torch.zeros_like(self.sums[:, :1])], 1)
        self.weights = torch.cat([self.weights[:, 1:], torch.zeros_like(self.weights[:, :1])], 1)
        return action
