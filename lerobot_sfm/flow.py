"""Flow matching on placements: the path, the velocity network, the solver.

Path (linear interpolant, noise at ``t = 0``, data at ``t = 1``):

    Z_t = (1 - t) Z_0 + t R,    Z_0 ~ N(0, sigma^2 I),    target velocity  dZ/dt = R - Z_0

Endpoint estimate from any point on the path: ``R_flow = Z_t + (1 - t) v(Z_t, t, h)``.

Velocity network: one token per atom,
``h_j = Linear(Z_t[j, :]) + psi(w_j) + shape(dt_j) + MLP(t)``, self-attention blocks over the ``M``
tokens with AdaLN conditioning on ``c = MLP(t) + h + length``, and a head back to an ``L``-vector
per token. Tokens carry no per-atom table, so a pruned (smaller) dictionary needs no change.

Guidance: ``v = v_null + s (v_cond - v_null)``, where ``v_null`` uses a learned null context.

Self-conditioning (Chen, Zhang & Hinton 2022, "Analog Bits"), optional: the network also reads its
own previous estimate of the clean endpoint. In training, half the rows get the estimate of a first
pass that saw none (zeros), without gradient, and the other half zeros; in sampling, each step gets
the endpoint that the step before it implied (:func:`lerobot_sfm.model.sample_flow`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn


def interpolate(z0: Tensor, target: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Point ``Z_t`` on the path and the target velocity ``R - Z_0``; ``t`` is ``(B,)``."""
    tt = t.view(-1, *([1] * (target.dim() - 1)))
    return (1 - tt) * z0 + tt * target, target - z0


def repeat_draws(draws: int, *tensors: Tensor | None) -> tuple[Tensor | None, ...]:
    """Each tensor's rows repeated ``draws`` times (row ``i`` becomes rows ``i * draws`` to ``i * draws
    + draws - 1``; None stays None): the batch of ``draws`` noise draws per trajectory. One draw returns
    the tensors themselves, strides included, so that ``randn_like`` of them draws the noise it drew
    before this option existed (a documented run then trains bit for bit as it did)."""
    if draws == 1:
        return tensors
    return tuple(None if x is None else x.repeat_interleave(draws, 0) for x in tensors)


def mean_over_draws(values: Tensor, draws: int) -> Tensor:
    """``(B * draws,)`` per-draw values laid out by :func:`repeat_draws` to their ``(B,)`` means."""
    return values.view(-1, draws).mean(1)


def check_time_shift(shift: float) -> None:
    """Raise ``ValueError`` unless ``time_shift`` is a positive number."""
    if not shift > 0:
        raise ValueError(f"time_shift must be > 0 (1: uniform times), got {shift}")


def shift_time(t: Tensor, shift: float) -> Tensor:
    """Times ``t`` in ``[0, 1]`` moved towards the noise (``shift > 1``) or the data (``shift < 1``):
    ``t / (t + shift (1 - t))``, Stable Diffusion 3's timestep shift (Esser et al. 2024) in this file's
    convention (noise at ``t = 0``). Applied to training's uniform draws of ``t`` and to the sampler's
    grid alike, so both spend their effort at the same part of the path. ``shift = 1`` returns ``t``
    itself (a run without the option trains and samples bit for bit as before it existed)."""
    check_time_shift(shift)
    return t if shift == 1 else t / (t + shift * (1 - t))


def time_grid(steps: int, shift: float = 1.0) -> list[float]:
    """The ``steps + 1`` times ``0 = t_0 < ... < t_steps = 1`` the sampler visits: uniform, then
    :func:`shift_time`."""
    uniform = torch.arange(steps + 1, dtype=torch.float64) * (1.0 / steps)
    return shift_time(uniform, shift).tolist()


def endpoint(z_t: Tensor, t: Tensor, velocity: Tensor) -> Tensor:
    """Predicted clean endpoint ``R_flow = Z_t + (1 - t) v``."""
    return z_t + (1 - t.view(-1, *([1] * (z_t.dim() - 1)))) * velocity


def sinusoidal(x: Tensor, dim: int, max_period: float = 10_000.0) -> Tensor:
    """``(...,)`` scalars to ``(..., dim)`` sinusoidal features."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=x.device, dtype=torch.float32) / half)
    args = x.to(torch.float32)[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class AdaLNBlock(nn.Module):
    """Pre-norm self-attention and MLP, each modulated by the condition (shift, scale, gate)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.modulation = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.modulation.weight)  # AdaLN-zero: every block starts as the identity
        nn.init.zeros_(self.modulation.bias)

    def forward(self, tokens: Tensor, cond: Tensor) -> Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(cond)[:, None].chunk(6, dim=-1)
        h = self.norm1(tokens) * (1 + scale1) + shift1
        tokens = tokens + gate1 * self.attn(h, h, h, need_weights=False)[0]
        h = self.norm2(tokens) * (1 + scale2) + shift2
        return tokens + gate2 * self.mlp(h)


class ConditionedTransformer(nn.Module):
    """What the velocity networks share: time and context conditioning, AdaLN blocks, output head.

    A subclass registers its token embeddings first, then calls :meth:`add_conditioned_layers` (the
    order of registration fixes the initial weights that a seed gives), and supplies the tokens.
    """

    length: int
    dim: int

    def add_conditioned_layers(
        self, dim: int, depth: int, heads: int, cond_dim: int, out_features: int
    ) -> None:
        """Register ``time``, ``timeline``, ``context``, ``null_context``, ``blocks``, ``norm_out``,
        ``modulation_out`` and ``head`` (``dim`` to ``out_features``), in that order; the output
        modulation and the head start at zero, so an untrained network predicts zero velocity."""
        self.time = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.timeline = nn.Linear(dim, dim)
        self.context = nn.Linear(cond_dim, dim) if cond_dim > 0 else None
        self.null_context = nn.Parameter(torch.zeros(dim))
        self.blocks = nn.ModuleList(AdaLNBlock(dim, heads) for _ in range(depth))
        self.norm_out = nn.LayerNorm(dim, elementwise_affine=False)
        self.modulation_out = nn.Linear(dim, 2 * dim)
        self.head = nn.Linear(dim, out_features)
        self.context_token = None  # see add_context_token
        self.previous_in = None  # see add_self_condition
        for layer in (self.modulation_out, self.head):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def add_context_token(self) -> None:
        """Register ``context_token``: the context also enters as one more token that every token
        attends to (beside the AdaLN modulation, which scales and shifts all tokens alike). Call it
        after every other layer, so that a seed gives the other layers the weights it gave before."""
        self.context_token = nn.Linear(self.dim, self.dim)

    def add_self_condition(self, in_features: int) -> None:
        """Register ``previous_in``: the embedding of the network's previous endpoint estimate
        (self-conditioning), ``in_features`` per token. Zero-initialised, so an untrained one adds
        nothing; call it after every other layer, so that a seed gives the other layers the weights
        it gave before."""
        self.previous_in = nn.Linear(in_features, self.dim)
        nn.init.zeros_(self.previous_in.weight)
        nn.init.zeros_(self.previous_in.bias)

    def embed_previous(self, tokens: Tensor, previous: Tensor | None) -> Tensor:
        """``tokens`` plus the embedded previous estimate ``previous`` (``(B, N, in_features)``, laid
        out as the tokens; None: no estimate yet, read as zeros), for a self-conditioned network."""
        if self.previous_in is None:
            if previous is not None:
                raise ValueError(
                    "this network was built without self_condition=True, so it cannot read a previous estimate"
                )
            return tokens
        if previous is None:
            previous = tokens.new_zeros(*tokens.shape[:2], self.previous_in.in_features)
        return tokens + self.previous_in(previous)

    def context_embedding(self, context: Tensor | None, drop: Tensor | None, batch: int) -> Tensor:
        """``(B, dim)``: the embedded context, or the learned null context (none, or where ``drop``)."""
        if context is None or self.context is None:
            return self.null_context.expand(batch, -1)
        h = self.context(context)
        return h if drop is None else torch.where(drop[:, None], self.null_context.expand_as(h), h)

    def features(
        self,
        tokens: Tensor,
        time: Tensor,
        context: Tensor | None,
        drop: Tensor | None,
        valid_len: Tensor,
    ) -> Tensor:
        """``(B, N, dim)`` tokens (time embedding not yet added) through the blocks, normalised and
        modulated: what ``head`` reads."""
        h = self.context_embedding(context, drop, tokens.shape[0])
        cond = time + self.timeline(sinusoidal(valid_len, self.dim, 2 * self.length)) + h
        n = tokens.shape[1]
        tokens = tokens + time[:, None]
        if self.context_token is not None:
            tokens = torch.cat([tokens, self.context_token(h)[:, None]], 1)
        for block in self.blocks:
            tokens = block(tokens, cond)
        shift, scale = self.modulation_out(cond)[:, None].chunk(2, dim=-1)
        return self.norm_out(tokens[:, :n]) * (1 + scale) + shift


class VelocityNet(ConditionedTransformer):
    """``v_theta(Z_t, t, h)``: ``(B, M, L)`` placements to ``(B, M, L)`` velocities.

    Args:
        length: ``L``, the timeline.
        channels, max_len: ``C`` and ``K`` of the dictionary (for the atom-shape embedding).
        dim, depth, heads: transformer size.
        cond_dim: size of the context vector ``h`` (0: unconditional only).
        time_tokens: add one token per time step beside the atom tokens (see below).
        context_token: the context also enters as a token (:meth:`add_context_token`).
        hint: each atom token also embeds an ``L``-vector of context features of its own
            (``forward``'s ``hint``, ``(B, M, L)``), added to the embedding of its onset row.
        self_condition: each atom token also embeds its row of the previous endpoint estimate
            (``forward``'s ``previous``, ``(B, M, L)``; :func:`self_conditioning_input`).

    With ``time_tokens``, step ``t``'s token is the sum of the embeddings of the atoms whose onset
    probability sits in column ``t`` (``Z_t[:, t]^T`` times the atom tokens) plus a position
    embedding, so attention sees the order of events along the timeline, which one linear map of an
    atom's onset row compresses. Each step token's output is read back against every atom's
    embedding (a bilinear map), so the layout stays independent of ``M`` (pruning still works) and,
    zero-initialised, adds nothing at the start of training.
    """

    def __init__(
        self,
        length: int,
        channels: int,
        max_len: int,
        dim: int = 128,
        depth: int = 3,
        heads: int = 4,
        cond_dim: int = 0,
        time_tokens: bool = False,
        context_token: bool = False,
        hint: bool = False,
        self_condition: bool = False,
    ) -> None:
        super().__init__()
        self.length, self.dim = length, dim
        self.row_in = nn.Linear(length, dim)
        self.duration = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.shape = nn.Linear(channels * max_len, dim)
        self.add_conditioned_layers(dim, depth, heads, cond_dim, out_features=length)
        self.step_position = self.step_head = None
        if time_tokens:  # registered last: without them a seed gives the same weights as before
            self.register_buffer(
                "positions",
                sinusoidal(torch.arange(length, dtype=torch.float32), dim, 2 * length),
                persistent=False,
            )
            self.step_position = nn.Linear(dim, dim)
            self.step_head = nn.Linear(dim, dim)
            nn.init.zeros_(self.step_head.weight)
            nn.init.zeros_(self.step_head.bias)
        if context_token:
            self.add_context_token()
        self.hint_in = None
        if hint:  # registered last and zero-initialised: an untrained hint changes nothing
            self.hint_in = nn.Linear(length, dim)
            nn.init.zeros_(self.hint_in.weight)
            nn.init.zeros_(self.hint_in.bias)
        if self_condition:
            self.add_self_condition(length)

    def forward(
        self,
        z_t: Tensor,
        t: Tensor,
        widths: Tensor,
        effective_atoms: Tensor,
        context: Tensor | None = None,
        drop: Tensor | None = None,
        valid_len: Tensor | None = None,
        hint: Tensor | None = None,
        previous: Tensor | None = None,
    ) -> Tensor:
        b = z_t.shape[0]
        if valid_len is None:
            valid_len = torch.full((b,), float(self.length), device=z_t.device)
        atom_tokens = self.duration(sinusoidal(widths, self.dim, 4 * self.length)) + self.shape(
            effective_atoms.flatten(1)
        )
        time = self.time(sinusoidal(t * 1000, self.dim))  # once: in the tokens and in the condition
        tokens = self.row_in(z_t) + atom_tokens[None]
        if hint is not None:
            if self.hint_in is None:
                raise ValueError("this network was built without hint=True, so it cannot read a hint")
            tokens = tokens + self.hint_in(hint)
        tokens = self.embed_previous(tokens, previous)
        if self.step_head is None:
            return self.head(self.features(tokens, time, context, drop, valid_len))
        m = z_t.shape[1]
        steps = z_t.transpose(1, 2) @ atom_tokens + self.step_position(self.positions)[None]
        out = self.features(torch.cat([tokens, steps], 1), time, context, drop, valid_len)
        from_steps = (self.step_head(out[:, m:]) @ atom_tokens.T).transpose(1, 2)
        return self.head(out[:, :m]) + from_steps


VelocityFn = Callable[[Tensor, Tensor], Tensor]


class DenseVelocityNet(ConditionedTransformer):
    """``v_theta(Z_t, t, h)``: ``(B, C, L)`` noisy coordinates to ``(B, C, L)`` outputs, one token a step.

    Mirrors :class:`VelocityNet` with time steps for tokens: the per-atom duration and shape
    embeddings become a per-step position embedding (fixed sinusoid, learned projection). The dense
    ablation's network (coordinates), and the sequence flows' (one-hot atom ids per slot, giving
    their logits: :class:`lerobot_sfm.sequence.ChainSequenceFlow`, ``SFMModelConfig.flow_space``).
    """

    def __init__(
        self,
        length: int,
        channels: int,
        dim: int = 128,
        depth: int = 3,
        heads: int = 4,
        cond_dim: int = 0,
        self_condition: bool = False,
        context_token: bool = False,
    ) -> None:
        super().__init__()
        self.length, self.dim = length, dim
        self.step_in = nn.Linear(channels, dim)
        self.register_buffer(
            "positions",
            sinusoidal(torch.arange(length, dtype=torch.float32), dim, 2 * length),
            persistent=False,
        )
        self.position = nn.Linear(dim, dim)
        self.add_conditioned_layers(dim, depth, heads, cond_dim, out_features=channels)
        if self_condition:  # registered last: without it a seed gives the same weights as before
            self.add_self_condition(channels)
        if context_token:
            self.add_context_token()

    def forward(
        self,
        z_t: Tensor,
        t: Tensor,
        context: Tensor | None = None,
        drop: Tensor | None = None,
        valid_len: Tensor | None = None,
        previous: Tensor | None = None,
    ) -> Tensor:
        b = z_t.shape[0]
        if valid_len is None:
            valid_len = torch.full((b,), float(self.length), device=z_t.device)
        tokens = self.step_in(z_t.transpose(1, 2)) + self.position(self.positions)[None]
        tokens = self.embed_previous(tokens, None if previous is None else previous.transpose(1, 2))
        time = self.time(sinusoidal(t * 1000, self.dim))
        return self.head(self.features(tokens, time, context, drop, valid_len)).transpose(1, 2)


def self_conditioning_input(first_pass: Callable[[], Tensor], rate: float = 0.5) -> Tensor:
    """The previous-estimate input of one training batch: for a random ``rate`` of the rows, the
    endpoint estimate ``first_pass()`` gives (the network fed no estimate), without gradient, as
    Analog Bits trains it; zeros for the rest, so the network also learns to start from none."""
    with torch.no_grad():
        estimate = first_pass().detach()
    keep = torch.rand(estimate.shape[0], device=estimate.device) < rate
    return estimate * keep.to(estimate.dtype).view(-1, *([1] * (estimate.dim() - 1)))


def guided(velocity: Callable[[Tensor, Tensor, bool], Tensor], scale: float) -> VelocityFn:
    """Classifier-free guidance ``v_null + s (v_cond - v_null)``; ``s = 1`` is one conditional pass."""
    if scale == 1.0:
        return lambda z, t: velocity(z, t, False)

    def combined(z: Tensor, t: Tensor) -> Tensor:
        null = velocity(z, t, True)  # once: two network calls a step, not three
        return null + scale * (velocity(z, t, False) - null)

    return combined


def integrate(
    velocity: VelocityFn,
    z0: Tensor,
    steps: int,
    method: str = "euler",
    project: Callable[[Tensor, float], Tensor] | None = None,
    shift: float = 1.0,
    start: float = 0.0,
) -> Tensor:
    """Solve ``dZ/dt = v(Z, t)`` from ``t = start`` to ``1`` in ``steps`` steps on :func:`time_grid`
    (uniform unless ``shift`` moves it, as training's times were moved), the grid squeezed onto
    ``[start, 1]`` so that ``steps`` stays the number of network calls; ``z0`` is then ``Z_start``.

    ``euler`` costs one network call a step; ``heun`` (second order, trapezoidal) two.
    One Euler step is exactly the endpoint prediction ``R_flow`` at ``t = 0``.
    ``project(z, t)``, applied after every step, puts known parts of ``Z`` back on their path
    (conditioning by replacement, as for inpainting).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if method not in ("euler", "heun"):
        raise ValueError(f"unknown sampler {method!r}: use 'euler' or 'heun'")
    if not 0.0 <= start < 1.0:
        raise ValueError(f"start must be in [0, 1) (the time the path starts from), got {start}")
    z, times = z0, [start + (1.0 - start) * t for t in time_grid(steps, shift)]
    for now, next_time in zip(times[:-1], times[1:], strict=True):
        t, dt = torch.full((z.shape[0],), now, device=z.device, dtype=z.dtype), next_time - now
        v = velocity(z, t)
        if method == "heun":
            v = 0.5 * (v + velocity(z + dt * v, t + dt))
        z = z + dt * v
        if project is not None:
            z = project(z, next_time)
    return z
