"""The dense flow-matching ablation: the same flow network generating coordinates, no primitives.

The paper's "without primitives" row, and the baseline of benchmarks B2 and B3. Everything that is
not the dictionary is kept from :mod:`lerobot_sfm.flow` and :class:`lerobot_sfm.model.SFMModel`,
so that a gap between the two measures what composing from atoms buys, not a change of network:

    Z_t = (1 - t) Z_0 + t x,    Z_0 ~ N(0, sigma^2 I),    target velocity  x - Z_0

on the ``(C, L)`` trajectory itself. Tokens are the ``L`` time steps
(``Linear(C -> dim) + position + MLP(t)``) instead of the ``M`` atoms; the AdaLN blocks, the
conditioning on time, context (a learned null context for classifier-free dropout) and timeline
length, the zero-initialised output head, the guidance rule and the ODE solver are the shared ones.
The loss is the flow-matching MSE on valid steps only, so padded or undefined steps (step 0 of the
displacement frame) train nothing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from .flow import (
    DenseVelocityNet,
    check_time_shift,
    endpoint,
    interpolate,
    mean_over_draws,
    repeat_draws,
    self_conditioning_input,
    shift_time,
)
from .model import check_batch, check_flow_draws, check_source_noise, context_encoder, sample_flow


@dataclass
class DenseFlowConfig:
    """Sizes of the dense flow; the fields it shares with :class:`SFMModelConfig` mean the same.

    Attributes:
        channels: ``C``, coordinates per step.
        length: ``L``, the timeline (one token per step).
        cond_dim: size of the conditioning features (0: unconditional generation only).
        dim, depth, heads: the velocity network's transformer.
        context_hidden: width of the context encoder MLP.
        sigma: std of the flow's source noise ``Z_0``.
        p_uncond: probability of dropping the context in training (for guidance).
        guidance: classifier-free guidance scale at sampling (1: no guidance).
        sample_steps: ODE steps at sampling.
        sampler: ``"euler"`` or ``"heun"``.
        time_shift: where along the path training draws its times and the sampler takes its steps
            (:func:`lerobot_sfm.flow.shift_time`): above 1 nearer the noise, below 1 nearer the data,
            1 uniform (the default).
        flow_draws: noise draws per trajectory, averaged (as :class:`SFMModelConfig`'s).
        self_condition: the network also reads its previous endpoint estimate (as
            :class:`SFMModelConfig`'s; :mod:`lerobot_sfm.flow`).
    """

    channels: int
    length: int
    cond_dim: int = 0
    dim: int = 128
    depth: int = 3
    heads: int = 4
    context_hidden: int = 256
    sigma: float = 1.0
    p_uncond: float = 0.1
    guidance: float = 1.0
    sample_steps: int = 10
    sampler: str = "euler"
    time_shift: float = 1.0
    flow_draws: int = 1
    self_condition: bool = False

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the field to change when the sizes cannot work together."""
        if self.channels < 1:
            raise ValueError(f"channels must be >= 1, got {self.channels}")
        if self.length < 1:
            raise ValueError(f"length must be >= 1, got {self.length}")
        if self.sampler not in ("euler", "heun"):
            raise ValueError(f"sampler must be 'euler' or 'heun', got {self.sampler!r}")
        check_time_shift(self.time_shift)
        if self.dim % self.heads:
            raise ValueError(f"dim ({self.dim}) must be divisible by heads ({self.heads})")
        if self.sample_steps < 1:
            raise ValueError(f"sample_steps must be >= 1, got {self.sample_steps}")
        check_flow_draws(self.flow_draws)

    def to_dict(self) -> dict:
        return asdict(self)


def timeline_length(valid: Tensor) -> Tensor:
    """``(B,)`` steps up to the last valid one: the length signal :class:`SFMModel` conditions on."""
    steps = torch.arange(valid.shape[-1], device=valid.device)
    return (valid * (steps + 1)).amax(-1).to(torch.float32)


class DenseFlowModel(nn.Module):
    """Flow matching directly on coordinates ``(B, C, L)``, with :class:`SFMModel`'s interface.

    ``loss`` and ``generate`` take and return what :class:`SFMModel`'s do (trajectories in the
    model's frame), so :class:`lerobot_sfm.forecast.Forecaster` and the benchmarks swap one for the
    other. There is no dictionary: no placements, no ``reconstruct``, no pruning.
    """

    def __init__(self, config: DenseFlowConfig) -> None:
        super().__init__()
        config.validate()
        self.config = c = config
        self.context_encoder = context_encoder(c)
        self.velocity = DenseVelocityNet(
            c.length,
            c.channels,
            c.dim,
            c.depth,
            c.heads,
            cond_dim=c.dim if c.cond_dim else 0,
            self_condition=c.self_condition,
        )

    # ----------------------------------------------------------------------------- input checks
    def check_inputs(
        self, x: Tensor | None = None, valid: Tensor | None = None, cond: Tensor | None = None
    ) -> None:
        """Raise ``ValueError`` naming the problem for a trajectory batch of the wrong kind."""
        check_batch(self.config, x, valid, cond)

    # ----------------------------------------------------------------------------- flow
    def encode_context(self, cond: Tensor | None) -> Tensor | None:
        return None if cond is None or self.context_encoder is None else self.context_encoder(cond)

    def velocity_field(
        self,
        z: Tensor,
        t: Tensor,
        h: Tensor | None,
        drop: Tensor | None = None,
        valid_len: Tensor | None = None,
        previous: Tensor | None = None,
    ) -> Tensor:
        return self.velocity(z, t, h, drop, valid_len, previous)

    def loss(
        self,
        x: Tensor,
        valid: Tensor | None = None,
        cond: Tensor | None = None,
        noise: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Flow-matching MSE per trajectory ``(B,)`` over valid steps, and its parts (each ``(B,)``).
        ``noise`` ``(B, C, L)`` fixes each trajectory's source draw ``Z_0``, as
        :meth:`lerobot_sfm.model.SFMModel.loss`'s does.

        ``endpoint`` is the squared error of the one-step estimate ``Z_t + (1 - t) v`` against
        ``x``: the dense counterpart of ``psi_rec``, logged only.
        """
        c = self.config
        self.check_inputs(x, valid, cond)
        b = x.shape[0]
        valid = torch.ones(b, c.length, dtype=torch.bool, device=x.device) if valid is None else valid.bool()
        draws = c.flow_draws
        check_source_noise(noise, x.shape)
        x, valid, h, noise = repeat_draws(draws, x, valid, self.encode_context(cond), noise)
        mask = valid[:, None].to(x.dtype)
        count = valid.sum(-1).clamp(min=1) * c.channels
        z0 = c.sigma * torch.randn_like(x) if noise is None else noise.to(x)
        t = shift_time(torch.rand(b * draws, device=x.device), c.time_shift)
        z_t, v_target = interpolate(z0, x, t)
        drop = torch.rand(b * draws, device=x.device) < c.p_uncond if h is not None else None
        length = timeline_length(valid)
        previous = None
        if c.self_condition:
            previous = self_conditioning_input(
                lambda: endpoint(z_t, t, self.velocity_field(z_t, t, h, drop, length))
            )
        v = self.velocity_field(z_t, t, h, drop, length, previous)
        fm = mean_over_draws(((v - v_target) ** 2 * mask).sum((1, 2)) / count, draws)
        with torch.no_grad():
            x_end = z_t + (1 - t)[:, None, None] * v
            end = mean_over_draws(((x_end - x) ** 2 * mask).sum((1, 2)) / count, draws)
        return fm, {"flow": fm, "endpoint": end}

    # ----------------------------------------------------------------------------- sampling
    def generate(
        self, cond: Tensor | None = None, num_samples: int = 1, grad: bool = False, **options
    ) -> Tensor:
        """Sampled trajectories ``(B, num_samples, C, L)`` in the model's frame.

        ``options`` are :func:`~lerobot_sfm.model.sample_flow`'s, as for
        :meth:`SFMModel.sample_placement`; here ``known`` ``(B, C, L)`` coordinates with
        ``known_mask`` ``(B, 1, L)`` fix those steps (an observed prefix) exactly. Steps at or past
        ``valid_len`` are zero. ``grad`` keeps the gradients (for best-of-K tuning).
        """
        with torch.set_grad_enabled(grad):
            x, inside = sample_flow(self, self.config.channels, cond, num_samples, **options)
        return (x * inside).reshape(-1, num_samples, *x.shape[1:])
