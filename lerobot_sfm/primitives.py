"""The primitive dictionary: masked atoms with learnable lengths.

Each of the ``M`` atoms is a ``C x K`` array ``d_j`` plus one unconstrained scalar ``phi_j``:

    soft width       w_j    = 1 + (K - 1) * sigmoid(phi_j)             in (1, K)
    length mask      m_{j,s} = sigmoid(alpha * (w_j - s - 1/2))         s = 0..K-1
    effective atom   dt_j   = d_j * m_j                                 a segment anchored at s = 0
    integer length   wbar_j = round(w_j), straight-through              in 1..K

All index arithmetic (which steps an event covers, where it ends) uses ``wbar_j``; the soft mask
keeps the lengths learnable.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn


class PrimitiveDictionary(nn.Module):
    """``M`` atoms of ``C`` coordinates and at most ``K`` steps, each with a learnable length.

    Args:
        num_atoms: ``M``.
        channels: ``C``, the coordinate count of the trajectories the atoms compose.
        max_len: ``K``, the longest duration an atom can take.
        alpha: steepness of the length mask; large values make the mask a crisp step.
        init_width: starting soft width of every atom, in steps (defaults to ``K / 2``).
        use_length_mask: ``False`` is the "without mask" ablation: every atom has length ``K``.
    """

    def __init__(
        self,
        num_atoms: int,
        channels: int,
        max_len: int,
        alpha: float = 4.0,
        init_width: float | None = None,
        use_length_mask: bool = True,
    ) -> None:
        super().__init__()
        if num_atoms < 1 or channels < 1 or max_len < 1:
            raise ValueError(
                f"the dictionary needs num_atoms, channels and max_len >= 1, got "
                f"{num_atoms}, {channels}, {max_len}"
            )
        self.num_atoms, self.channels, self.max_len = num_atoms, channels, max_len
        self.alpha = float(alpha)
        self.use_length_mask = use_length_mask
        self.atoms = nn.Parameter(0.1 * torch.randn(num_atoms, channels, max_len))
        width = max_len / 2 if init_width is None else float(init_width)
        frac = min(max((width - 1) / max(max_len - 1, 1), 1e-3), 1 - 1e-3)
        self.width_logits = nn.Parameter(torch.full((num_atoms,), float(torch.logit(torch.tensor(frac)))))
        self._frozen: dict[str, Tensor] | None = None

    @contextmanager
    def frozen(self) -> Iterator[None]:
        """Inside this block (without gradients) each derived tensor is computed once.

        Sampling asks for them at every network step and again for synthesis while the parameters
        stay put; outside the block, and wherever gradients are on, they are computed afresh.
        Nested blocks share the outer one's tensors.
        """
        if self._frozen is not None or torch.is_grad_enabled():
            yield
            return
        self._frozen = {}
        try:
            yield
        finally:
            self._frozen = None

    def _derived(self, name: str, compute: Callable[[], Tensor]) -> Tensor:
        if self._frozen is None or torch.is_grad_enabled():
            return compute()
        if name not in self._frozen:
            self._frozen[name] = compute()
        return self._frozen[name]

    def soft_widths(self) -> Tensor:
        """``(M,)`` soft widths ``w_j`` in ``(1, K)``."""
        if not self.use_length_mask:
            return torch.full_like(self.width_logits, float(self.max_len))
        return self._derived("soft_widths", lambda: 1 + (self.max_len - 1) * torch.sigmoid(self.width_logits))

    def length_masks(self) -> Tensor:
        """``(M, K)`` soft length masks ``m_{j,s}``."""
        if not self.use_length_mask:
            return torch.ones(self.num_atoms, self.max_len, device=self.atoms.device)
        s = torch.arange(self.max_len, device=self.atoms.device, dtype=self.atoms.dtype)
        return self._derived(
            "length_masks", lambda: torch.sigmoid(self.alpha * (self.soft_widths()[:, None] - s - 0.5))
        )

    def effective_atoms(self) -> Tensor:
        """``(M, C, K)`` masked atoms ``dt_j = d_j * m_j``: the segments that synthesis copies."""
        return self._derived("effective_atoms", lambda: self.atoms * self.length_masks()[:, None, :])

    def integer_widths(self) -> Tensor:
        """``(M,)`` integer lengths ``round(w_j)`` in ``1..K``; the backward pass sees ``w_j``."""

        def compute() -> Tensor:
            w = self.soft_widths()
            hard = w.detach().round().clamp(1, self.max_len)
            return hard + w - w.detach()

        return self._derived("integer_widths", compute)

    @torch.no_grad()
    def init_from_segments(self, trajectories: Tensor, valid: Tensor | None = None, generator=None) -> None:
        """Start every atom as a random real segment of the data, k-means++ style seeding.

        Args:
            trajectories: ``(N, C, L)`` in the model's frame.
            valid: ``(N, L)`` booleans; segments are drawn only where all ``K`` steps are valid.
        """
        n, c, length = trajectories.shape
        if c != self.channels:
            raise ValueError(f"segments have {c} coordinates but the dictionary has {self.channels}")
        k = min(self.max_len, length)
        windows = trajectories.unfold(-1, k, 1)  # (N, C, L-k+1, k)
        ok = torch.ones(n, windows.shape[2], dtype=torch.bool, device=trajectories.device)
        if valid is not None:
            ok = valid.unfold(-1, k, 1).all(-1)
        candidates = windows.permute(0, 2, 1, 3)[ok]  # (P, C, k)
        if len(candidates) == 0:
            raise ValueError("no fully valid segment of max_len steps to initialise atoms from")
        pick = torch.randint(len(candidates), (self.num_atoms,), generator=generator)
        self.atoms.zero_()
        self.atoms[:, :, :k] = candidates[pick].to(self.atoms)

    @torch.no_grad()
    def keep(self, mask: Tensor) -> None:
        """Drop the atoms where ``mask`` (``(M,)`` booleans) is False, in place."""
        if mask.dtype != torch.bool or mask.shape != (self.num_atoms,):
            raise ValueError(f"keep mask must be ({self.num_atoms},) booleans, got {tuple(mask.shape)}")
        if not mask.any():
            raise ValueError("pruning would remove every atom; lower the usage threshold")
        self.atoms = nn.Parameter(self.atoms[mask].clone())
        self.width_logits = nn.Parameter(self.width_logits[mask].clone())
        self.num_atoms = int(mask.sum())
