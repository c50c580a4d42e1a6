"""The joint model: dictionary side and flow side trained through one graph.

    loss = Psi(R_dec) + ||v(Z_t, t, h) - (R_dec - Z_0)||^2 + beta * Psi(R_flow)

``R_dec`` is the placement the dictionary side infers for the trajectory (straight-through
Bernoulli over the placement encoder's logits, the paper's per-trajectory table, or the exact
least-energy tiling by dynamic programming, which has no parameters), ``R_flow`` the
flow's endpoint estimate. With ``flow_output="posterior"`` the middle term is the cross-entropy of
the network's per-step onset distribution against ``R_dec`` (the velocity then follows from that
distribution); with ``"endpoint"`` the network gives ``R_flow`` itself and the velocity follows
from it. Sampling integrates the flow from noise, thresholds at 0.5 (the tiling
takes the nearest chain of events instead) and synthesises the trajectory from the dictionary:
every step of the output is a step of an atom.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .energy import EnergyWeights, legality_energy, reconstruction, step_weights
from .flow import (
    DenseVelocityNet,
    VelocityNet,
    check_time_shift,
    endpoint,
    guided,
    integrate,
    interpolate,
    mean_over_draws,
    repeat_draws,
    self_conditioning_input,
    shift_time,
)
from .placement import (
    SEQUENCE_GRADIENTS,
    Event,
    PlacementEncoder,
    PlacementTable,
    best_chain,
    binarize,
    chain_event_costs,
    chain_sequence,
    continuity_costs,
    decompose,
    event_costs,
    event_ends,
    gate,
    one_per_onset,
    sequence_chain,
    sequence_endpoint,
    sequence_points,
    straight_through_bernoulli,
    straight_through_categorical,
    straight_through_sequence,
    synthesize,
    tile,
    with_no_onset,
)
from .primitives import PrimitiveDictionary

PLACEMENTS = ("encoder", "table", "tiling")
ONSET_DRAWS = {"bernoulli": straight_through_bernoulli, "categorical": straight_through_categorical}
FLOW_OUTPUTS = ("velocity", "posterior", "endpoint")
FLOW_SPACES = ("placement", "sequence")
# smallest 1 - t by which an endpoint-parameterised velocity (E[R | Z_t] - Z_t) / (1 - t) is divided:
# the loss stays bounded near t = 1 (as in Li & He 2025), and Euler (t <= 1 - 1/steps) never reaches it
MIN_REMAINING = 0.05


@dataclass
class SFMModelConfig:
    """Sizes and weights of the joint model.

    Attributes:
        channels: ``C``, coordinates per step (2 for 2-D paths, the action dimension for a policy).
        length: ``L``, the timeline the placements live on.
        num_atoms: ``M``, dictionary size.
        max_atom_len: ``K``, the longest atom, ``<= L``.
        cond_dim: size of the conditioning features (0: unconditional generation only).
        alpha: steepness of the length masks.
        use_length_mask: False gives every atom length ``K`` (ablation "without mask").
        placement: how the dictionary side infers ``R_dec``: ``"encoder"`` (amortized logits,
            streams), ``"table"`` (per-trajectory logits, the paper's) or ``"tiling"`` (no
            parameters: the exact least-energy chain of atoms by dynamic programming,
            :func:`lerobot_sfm.placement.tile`; the atoms then learn as in k-means).
        onset_draw: how the encoder's and the table's logits become events in training.
            ``"bernoulli"``: a coin per atom and step (:func:`lerobot_sfm.placement.straight_through_bernoulli`),
            of which the most probable fired atom is kept at each step. ``"categorical"``: one draw
            per step among the atoms and "no onset"
            (:func:`lerobot_sfm.placement.straight_through_categorical`), so an atom's gradient reads
            "start this atom instead of the others" rather than "start one more". Both give the same
            events at ``sample=False``. Ignored by the tiling. Measured on B2 (``docs/benchmarks.md``):
            no categorical run collapses at lr 1e-3 and its atoms say the windows better, but the
            forecasts are no better (0.358/0.638 m against 0.341/0.587 with the Bernoulli and a
            retry at half the rate); hence off.
        num_trajectories: rows of the table when ``placement="table"``.
        encoder_hidden: width of the placement encoder.
        init_rate: starting onset probability per step.
        dim, depth, heads: the velocity network's transformer.
        context_hidden: width of the context encoder MLP.
        sigma: std of the flow's source noise ``Z_0``.
        beta: weight of ``Psi(R_flow)`` in the joint loss.
        p_uncond: probability of dropping the context in training (for guidance).
        guidance: classifier-free guidance scale at sampling (1: no guidance).
        sample_steps: ODE steps at sampling.
        sampler: ``"euler"`` or ``"heun"``.
        time_shift: where along the path training draws its times and the sampler takes its steps
            (:func:`lerobot_sfm.flow.shift_time`): above 1 nearer the noise, below 1 nearer the data,
            1 uniform (the default).
        flow_draws: noise draws ``(Z_0, t)`` per trajectory in the flow's terms (``flow`` and
            ``Psi(R_flow)``), averaged per trajectory (MAR's ``diffusion_batch_mul``, Li et al. 2024):
            more draws lower the variance of the flow's gradient at the same batch of data, for
            ``flow_draws`` passes of the velocity network; the dictionary side runs once.
        self_condition: the velocity network also reads its own previous estimate of the clean
            placement (Analog Bits' self-conditioning, Chen et al. 2022; :mod:`lerobot_sfm.flow`):
            training feeds half the rows the estimate of a first pass without gradient, sampling
            each step the endpoint the step before implied. One more network pass in training.
        detach_target: stop the flow target's gradient into the dictionary side (ablation).
        null_weight: weight of "no owner" in the gate's soft backward.
        time_tokens: give the velocity network one token per time step beside the atom tokens
            (:class:`lerobot_sfm.flow.VelocityNet`), so attention sees event order along the
            timeline; measured no better on B3 and B5 (``docs/benchmarks.md``), hence off.
        context_token: the context ``h`` also enters the velocity network as one more token that
            the atom tokens attend to, beside METHOD's AdaLN modulation (which scales and shifts
            every atom token alike, so relating the context to one atom's shape is left to the MLPs).
        flow_output: what the velocity network's head gives. ``"velocity"``: ``v`` itself, trained by
            regression on ``R - Z_0`` (METHOD's objective). ``"posterior"``: at every step, logits
            over "atom j starts here" and "no onset" (fixed at 0); their softmax is the posterior
            mean ``E[R | Z_t]`` of a placement with at most one event a step, and the velocity is
            ``(E[R | Z_t] - Z_t) / (1 - t)``, the same flow. Trained with cross-entropy on the
            target's onsets (variational flow matching, Eijkelboom et al. 2024). Measured
            (``docs/benchmarks.md``): its endpoint explains PushT's 16-step chunks better, but it
            closes the loop no better there and generates B5's 100-step paths worse; hence off.
            ``"endpoint"``: the clean placement ``R_hat`` itself, the velocity ``(R_hat - Z_t) / (1 -
            t)`` and the loss METHOD's velocity regression on it (Li & He 2025's x-prediction): the
            network need not carry the noise ``Z_t`` of a whole onset row (``L`` values) through its
            ``dim``-wide token to give it back, which a velocity head must do when ``L > dim``.
            Measured (``docs/benchmarks.md``): on B5's 100-step paths level with the velocity in
            the forward displacement frame and better in the goal frame; on PushT's chunks (``L =
            16``) worse; hence off.
        flow_space: what the flow generates. ``"placement"``: the ``M x L`` onset matrix (METHOD's
            flow, atoms for tokens). ``"sequence"`` (needs ``placement="tiling"``): the tiling's chain
            written as the sequence of its atoms, ``L`` slots of one atom or "none" each, one-hot
            scaled to +-1 (:func:`lerobot_sfm.placement.sequence_points`), slots for tokens (the
            dense ablation's network); the network gives each slot's logits, trained by
            cross-entropy against the chain of ``R_dec``, and sampling heads for their softmax. Every
            point then decodes to a legal chain (:func:`lerobot_sfm.placement.sequence_chain`), where
            a blend of two placement matrices is no chain and the nearest-chain decoding guesses.
            The joint, conditional form of :class:`lerobot_sfm.sequence.ChainSequenceFlow`;
            ``Psi(R_flow)`` prices the chain of the logits' argmax (a constant: it trains the atoms
            only). Measured (``docs/benchmarks.md``): on B1 its chunks are four times closer to the
            demonstrations offline, it trains in half the time, and it closes the loop level with the
            placement flow, not better; on B2 (five scenes, untuned) it forecasts closer than the
            encoder's placement flow in every scene. Off by default: METHOD's flow is the
            placement's. Default ``"placement"``.
        sequence_gradient: how a sequence flow's sampled chain passes gradients (``generate(grad=True)``,
            best-of-K tuning; the chain itself is the same): ``"slots"``, each onset reads as its slot's
            atom probabilities; ``"chain"``, as the chain's expected onsets under those probabilities,
            so another atom's width moves every later onset
            (:func:`lerobot_sfm.placement.straight_through_sequence`). On B2's best-of-20 tuning
            ``"chain"`` ends 2 % / 5 % closer than ``"slots"`` on three scenes, both further than
            untuned. Default ``"slots"`` (the one B2's earlier tuned rows were made with).
        residual: add a small learned correction to the synthesis (METHOD's precision lever; off
            by default, so that every generated step is an atom's column verbatim).
        context_probe: weight of an auxiliary loss in training only: a linear read-out of the context
            features ``h`` regresses the trajectory itself, ``||x - W h||^2`` (``Psi_rec``'s form). The
            flow's loss reaches ``h`` mostly as noise (its target is ``R - Z_0``, whose few onsets
            are all that depend on the context), so ``h`` can learn little of what the trajectory
            owes to the context; the read-out gives it that signal directly. Sampling never uses it:
            the generated trajectory is still the atoms' composition. 0 (default): no read-out.
        context_hint: with ``context_probe``, the flow's network also sees, in every atom's token,
            how well that atom matches the read-out's trajectory at each onset (the tiling's
            per-step matching cost, :func:`lerobot_sfm.placement.event_costs`): the context then
            reaches each atom token by its own row, not only through the modulation all tokens share.
            Dropped with the context (guidance's null branch sees no hint). Default False.
        energy: weights of the legality energy.
    """

    channels: int
    length: int
    num_atoms: int = 64
    max_atom_len: int = 16
    cond_dim: int = 0
    alpha: float = 4.0
    use_length_mask: bool = True
    placement: str = "encoder"
    onset_draw: str = "bernoulli"
    num_trajectories: int = 0
    encoder_hidden: int = 64
    init_rate: float = 0.1
    dim: int = 128
    depth: int = 3
    heads: int = 4
    context_hidden: int = 256
    sigma: float = 1.0
    beta: float = 0.1
    p_uncond: float = 0.1
    guidance: float = 1.0
    sample_steps: int = 10
    sampler: str = "euler"
    time_shift: float = 1.0
    flow_draws: int = 1
    self_condition: bool = False
    detach_target: bool = False
    null_weight: float = 0.25
    time_tokens: bool = False
    context_token: bool = False
    flow_output: str = "velocity"
    flow_space: str = "placement"
    sequence_gradient: str = "slots"
    residual: bool = False
    context_probe: float = 0.0
    context_hint: bool = False
    energy: EnergyWeights = field(default_factory=EnergyWeights)

    def __post_init__(self) -> None:
        if isinstance(self.energy, dict):
            self.energy = EnergyWeights(**self.energy)
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the field to change when the sizes cannot work together."""
        if self.channels < 1:
            raise ValueError(f"channels must be >= 1, got {self.channels}")
        if self.max_atom_len < 1:
            raise ValueError(f"max_atom_len must be >= 1, got {self.max_atom_len}")
        if self.length < self.max_atom_len:
            raise ValueError(
                f"the timeline (length={self.length}) is shorter than the longest atom "
                f"(max_atom_len={self.max_atom_len}): lower max_atom_len or lengthen the timeline"
            )
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, got {self.placement!r}")
        if self.onset_draw not in ONSET_DRAWS:
            raise ValueError(f"onset_draw must be one of {tuple(ONSET_DRAWS)}, got {self.onset_draw!r}")
        if self.placement == "table" and self.num_trajectories < 1:
            raise ValueError("placement='table' needs num_trajectories (the table's row count)")
        if self.sampler not in ("euler", "heun"):
            raise ValueError(f"sampler must be 'euler' or 'heun', got {self.sampler!r}")
        check_time_shift(self.time_shift)
        if self.flow_output not in FLOW_OUTPUTS:
            raise ValueError(f"flow_output must be one of {FLOW_OUTPUTS}, got {self.flow_output!r}")
        if self.flow_output != "velocity" and self.sampler == "heun":
            raise ValueError(
                "sampler='heun' needs flow_output='velocity': Heun's last corrector evaluates the field at "
                f"t = 1, where the {self.flow_output}'s velocity (E[R | Z_t] - Z_t) / (1 - t) is undefined; "
                "use 'euler'"
            )
        check_flow_space(self)
        if self.sequence_gradient not in SEQUENCE_GRADIENTS:
            raise ValueError(
                f"sequence_gradient must be one of {SEQUENCE_GRADIENTS}, got {self.sequence_gradient!r}"
            )
        if self.context_probe < 0:
            raise ValueError(f"context_probe must be >= 0 (0: no read-out), got {self.context_probe}")
        if self.context_probe and self.cond_dim == 0:
            raise ValueError(
                "context_probe reads the context out: it needs a conditional model (cond_dim > 0)"
            )
        if self.context_hint and not self.context_probe:
            raise ValueError(
                "context_hint matches atoms against the context's read-out: set context_probe > 0"
            )
        if self.dim % self.heads:
            raise ValueError(f"dim ({self.dim}) must be divisible by heads ({self.heads})")
        check_flow_draws(self.flow_draws)

    def to_dict(self) -> dict:
        return asdict(self)


def check_flow_space(config) -> None:
    """Raise ``ValueError`` naming the settings to change when ``config.flow_space`` (an
    :class:`SFMModelConfig` or the policy's ``SFMConfig``) cannot go with the others."""
    c = config
    if c.flow_space not in FLOW_SPACES:
        raise ValueError(f"flow_space must be one of {FLOW_SPACES}, got {c.flow_space!r}")
    if c.flow_space == "placement":
        return
    clashes = {
        "placement='tiling'": c.placement != "tiling",
        "flow_output='velocity'": c.flow_output != "velocity",
        "sampler='euler'": c.sampler != "euler",
        "self_condition=False": c.self_condition,
        "time_tokens=False": c.time_tokens,
        "context_hint=False": c.context_hint,
    }
    if any(clashes.values()):
        needed = ", ".join(k for k, bad in clashes.items() if bad)
        raise ValueError(
            "flow_space='sequence' generates the tiling's chain as atom ids, with slots for tokens and "
            f"logits for output; it needs {needed}"
        )


def check_flow_draws(draws: int) -> None:
    """Raise ``ValueError`` unless ``flow_draws`` is a whole number of draws, at least one."""
    if not isinstance(draws, int) or draws < 1:
        raise ValueError(f"flow_draws must be an integer >= 1 (noise draws per trajectory), got {draws!r}")


def check_source_noise(noise: Tensor | None, shape: torch.Size) -> None:
    """Raise ``ValueError`` unless ``noise`` (a loss's fixed source draws) is None or has ``shape``."""
    if noise is not None and noise.shape != shape:
        raise ValueError(
            f"noise must be one source draw per trajectory, (B, rows, L) = {tuple(shape)}, got {tuple(noise.shape)}"
        )
    if noise is not None:
        check_finite("noise", noise)


def check_finite(name: str, value: Tensor) -> None:
    """Raise ``ValueError`` when ``value`` holds NaN or inf, naming it and where."""
    if not torch.isfinite(value).all():
        bad = (~torch.isfinite(value)).nonzero()[0].tolist()
        raise ValueError(f"{name} holds NaN or inf (first at index {bad}); clean or drop those samples")


def onset_posterior(logits: Tensor) -> Tensor:
    """``E[R | Z_t]`` ``(B, M, L)``: the softmax of :func:`with_no_onset` at every step, atom rows kept."""
    return with_no_onset(logits).softmax(1)[:, :-1]


def onset_cross_entropy(logits: Tensor, target: Tensor, steps: Tensor) -> Tensor:
    """``(B,)`` cross-entropy of the per-step onset distribution against ``target`` ``(B, M, L)``
    (at most one event a step), summed over the ``steps`` ``(B, L)`` that count.

    The target is detached whatever ``detach_target`` says: a log-loss is lowest for a step with
    no onset, so its gradient would teach a placement encoder to emit no events at all (measured:
    it does within 30 steps). The dictionary side still meets the flow through ``beta * Psi(R_flow)``.
    """
    target = target.detach()
    log_p = with_no_onset(logits).log_softmax(1)
    none = (1 - target.sum(1, keepdim=True)).clamp(min=0)
    nll = -(torch.cat([target, none], 1) * log_p).sum(1)
    return (nll * steps).sum(1)


def context_encoder(config) -> nn.Module | None:
    """The prefix/context encoder, an MLP from ``cond_dim`` features to the flow's width ``dim``
    (hidden ``context_hidden``); None for an unconditional model (``cond_dim = 0``)."""
    c = config
    if c.cond_dim == 0:
        return None
    return nn.Sequential(
        nn.Linear(c.cond_dim, c.context_hidden),
        nn.GELU(),
        nn.Linear(c.context_hidden, c.context_hidden),
        nn.GELU(),
        nn.Linear(c.context_hidden, c.dim),
    )


def check_batch(
    config,
    x: Tensor | None = None,
    valid: Tensor | None = None,
    cond: Tensor | None = None,
    min_length: int | None = None,
    maker: str = "the model generates",
) -> None:
    """Raise ``ValueError`` naming the problem for a batch that does not fit ``config`` (its
    ``channels``, ``length`` and ``cond_dim``): trajectories ``x`` ``(B, C, L)``, ``valid`` ``(B, L)``,
    the context ``cond`` ``(B, cond_dim)``. With ``min_length`` any timeline of at least that many
    steps is accepted instead of exactly ``length``; ``maker`` says what makes the coordinates."""
    c = config
    if x is not None:
        if x.dim() != 3:
            raise ValueError(
                f"trajectories must be (batch, channels, length) = (B, {c.channels}, {c.length}), "
                f"got rank {x.dim()} shape {tuple(x.shape)}"
            )
        if x.shape[1] != c.channels:
            raise ValueError(
                f"trajectories have {x.shape[1]} coordinates but {maker} {c.channels}: "
                f"build the model with channels={x.shape[1]} or select the matching features"
            )
        if min_length is not None and x.shape[2] < min_length:
            raise ValueError(
                f"trajectories have {x.shape[2]} steps, fewer than the longest atom (max_atom_len="
                f"{min_length}); pad them or use a dictionary of shorter atoms"
            )
        if min_length is None and x.shape[2] != c.length:
            raise ValueError(
                f"trajectories have {x.shape[2]} steps but the timeline is length={c.length}; pad "
                f"shorter ones and pass a validity mask"
            )
        check_finite("trajectory", x)
    if valid is not None and x is not None and valid.shape != (x.shape[0], x.shape[2]):
        raise ValueError(f"valid must be (B, L) = {(x.shape[0], x.shape[2])}, got {tuple(valid.shape)}")
    if cond is not None:
        if c.cond_dim == 0:
            raise ValueError("this model is unconditional (cond_dim=0) but a context was given")
        if cond.dim() != 2 or cond.shape[1] != c.cond_dim:
            raise ValueError(f"context must be (B, {c.cond_dim}), got {tuple(cond.shape)}")
        check_finite("context", cond)


def sample_flow(
    model: nn.Module,
    rows: int,
    cond: Tensor | None = None,
    num_samples: int = 1,
    *,
    noise: Tensor | None = None,
    steps: int | None = None,
    sampler: str | None = None,
    guidance: float | None = None,
    valid_len: Tensor | None = None,
    batch_size: int | None = None,
    known: Tensor | None = None,
    known_mask: Tensor | None = None,
    temperature: float = 1.0,
    snap: Callable[[Tensor, Tensor], Tensor] | None = None,
    init: Tensor | None = None,
    init_time: float = 0.0,
) -> tuple[Tensor, Tensor]:
    """Integrate a model's flow from ``Z_0`` to ``Z_1`` ``(B * num_samples, rows, L)``; also the mask
    ``(B * num_samples, 1, L)`` of the steps before ``valid_len``.

    The sampler of :class:`SFMModel` (``rows = M``, placements) and of the dense ablation (``rows =
    C``, coordinates): ``model`` has ``config`` (``length``, ``sigma``, ``guidance``,
    ``sample_steps``, ``sampler``, ``self_condition``), ``check_inputs``, ``encode_context`` and
    ``velocity_field``. ``noise`` fixes ``Z_0`` (zeros: the deterministic sample; samples of one context are
    consecutive rows); without it ``Z_0`` is drawn with std ``temperature * sigma`` (0 gives the
    deterministic sample too). ``valid_len`` ``(B * num_samples,)`` is each sample's timeline length
    (default ``L``). ``known`` ``(B, rows, L)`` with ``known_mask`` ``(B, 1, L)`` fixes those steps
    by replacement along the path (inpainting): after the last step they equal ``known`` exactly.
    Guidance (default ``config.guidance``) applies only with a context.

    ``init`` ``(B * num_samples, rows, L)``: a guess of each sample's clean endpoint (for a forecaster,
    a retrieved future written in the flow's space); the path then starts at ``t = init_time`` from
    the point the training paths pass there, ``(1 - t) Z_0 + t init``, and the flow integrates the
    rest (SDEdit's rule): ``init_time`` 0 ignores the guess, near 1 keeps it.

    ``snap(endpoint, inside)`` maps the flow's clean endpoint at each step to a point of the data's
    support (the tiling's nearest legal chain); every Euler step then heads for that point instead
    of the endpoint itself, ``v = (snap(Z_t + (1 - t) v) - Z_t) / (1 - t)``, so the last step lands
    on it exactly. Euler only: Heun's last step calls the field at ``t = 1``, where this one is undefined.

    A self-conditioned network (``config.self_condition``) reads, at each call, the endpoint
    ``Z_t + (1 - t) v`` of the velocity the previous call returned (none at the first step).

    Differentiable where the caller has gradients on (best-of-K tuning,
    :meth:`lerobot_sfm.forecast.Forecaster.tune_best_of`); the models' samplers turn them off.
    """
    c = model.config
    model.check_inputs(cond=cond)
    if batch_size is None:
        batch_size = cond.shape[0] if cond is not None else 1
    n = batch_size * num_samples
    device = next(model.parameters()).device
    shape = (n, rows, c.length)
    if temperature < 0:
        raise ValueError(f"temperature must be >= 0 (0: the deterministic sample), got {temperature}")
    if noise is None:
        noise = temperature * c.sigma * torch.randn(*shape, device=device)
    elif noise.shape != shape:
        raise ValueError(f"noise must be (B * num_samples, {rows}, L) = {shape}, got {tuple(noise.shape)}")
    z_start = noise
    if init is not None:
        if init.shape != shape:
            raise ValueError(f"init must be (B * num_samples, {rows}, L) = {shape}, got {tuple(init.shape)}")
        if not 0.0 <= init_time < 1.0:
            raise ValueError(f"init_time must be in [0, 1) (0 ignores init), got {init_time}")
        check_finite("init", init)
        z_start = (1 - init_time) * noise + init_time * init.to(noise)
    elif init_time:
        raise ValueError("init_time is where the path from init starts: pass init too, or leave init_time 0")
    h = model.encode_context(cond)
    if h is not None:
        h = h.repeat_interleave(num_samples, dim=0)
    if valid_len is None:
        valid_len = torch.full((n,), float(c.length), device=device)
    elif valid_len.shape != (n,):
        raise ValueError(f"valid_len must be (B * num_samples,) = ({n},), got {tuple(valid_len.shape)}")
    inside = (torch.arange(c.length, device=device)[None] < valid_len[:, None]).to(noise.dtype)[:, None]
    null = torch.ones(n, dtype=torch.bool, device=device)

    previous: Tensor | None = None  # the self-conditioned network's last endpoint estimate

    def velocity(z: Tensor, t: Tensor, use_null: bool) -> Tensor:
        return model.velocity_field(z, t, h, null if use_null else None, valid_len, previous)

    project = None
    if known is not None or known_mask is not None:
        if known is None or known_mask is None:
            raise ValueError("known and known_mask go together: pass both or neither")
        if known.shape != (batch_size, rows, c.length):
            raise ValueError(
                f"known must be (B, {rows}, L) = {(batch_size, rows, c.length)}, got {tuple(known.shape)}"
            )
        if known_mask.shape != (batch_size, 1, c.length):
            raise ValueError(
                f"known_mask must be (B, 1, L) = {(batch_size, 1, c.length)}, got {tuple(known_mask.shape)}"
            )
        check_finite("known", known)
        known = known.to(noise.dtype).repeat_interleave(num_samples, dim=0)
        keep = known_mask.bool().repeat_interleave(num_samples, dim=0)

        def project(z: Tensor, t: float) -> Tensor:
            # where, not a blend: at t = 1 the known steps are ``known`` bit for bit
            return torch.where(keep, (1 - t) * noise + t * known, z)

    scale = c.guidance if guidance is None else guidance
    fn = guided(velocity, scale if h is not None else 1.0)
    method = sampler or c.sampler
    if snap is not None:
        if method != "euler":
            raise ValueError(f"snapping the endpoint at every step needs the 'euler' sampler, got {method!r}")
        flow = fn

        def fn(z: Tensor, t: Tensor) -> Tensor:
            remaining = (1 - t).view(-1, 1, 1)  # t < 1 at every Euler step
            return (snap(z + remaining * flow(z, t), inside) - z) / remaining

    if c.self_condition:
        field = fn

        def fn(z: Tensor, t: Tensor) -> Tensor:
            # every network call of a step (guidance's two included) reads the endpoint the previous
            # step's final velocity implied: with snap, the chain it headed for
            nonlocal previous
            v = field(z, t)
            previous = endpoint(z, t, v).detach()
            return v

    if init is not None and project is not None:
        z_start = project(z_start, init_time)  # the known steps start on their own path, not the guess's
    z = integrate(fn, z_start, steps or c.sample_steps, method, project, c.time_shift, init_time)
    return z, inside


def medoid(samples: Tensor) -> Tensor:
    """``(B,)``: which of each row's ``N`` samples ``(B, N, ...)`` lies nearest the others (least sum of
    squared distances): the consensus sample, itself one of the samples (a real composition, where
    their mean would not be one)."""
    flat = samples.flatten(2)
    return torch.cdist(flat, flat).pow(2).sum(-1).argmin(-1)


def nearest(samples: Tensor, reference: Tensor) -> Tensor:
    """``(B,)``: which of each row's ``N`` samples ``(B, N, ...)`` lies nearest its ``reference``
    ``(B, ...)`` (least squared distance)."""
    return (samples - reference[:, None]).flatten(2).pow(2).sum(-1).argmin(-1)


class ResidualCorrection(nn.Module):
    """A small correction ``r(D(R), h)`` on top of the synthesis, ``(B, C, L)``.

    A finite dictionary quantises what it draws; a closed-loop policy can need finer control. This
    temporal conv net sees the composed trajectory and the context and is trained to predict what
    the composition misses, ``x - D(R_dec)`` (both detached, so it never bends the atoms or the
    placements). Its last layer starts at zero: an untrained correction is no correction.
    """

    def __init__(self, channels: int, context_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.context = nn.Linear(context_dim, hidden) if context_dim else None
        self.inp = nn.Conv1d(channels, hidden, 5, padding=2)
        self.blocks = nn.ModuleList(
            nn.Conv1d(hidden, hidden, 5, padding=2 * d, dilation=d) for d in (1, 2, 4)
        )
        self.out = nn.Conv1d(hidden, channels, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, composed: Tensor, h: Tensor | None) -> Tensor:
        z = self.inp(composed)
        if self.context is not None and h is not None:
            z = z + self.context(h)[:, :, None]
        z = nn.functional.gelu(z)
        for block in self.blocks:
            z = z + nn.functional.gelu(block(z))
        return self.out(z)


class SFMModel(nn.Module):
    """Sparse compositional flow matching over a learned primitive dictionary."""

    def __init__(self, config: SFMModelConfig) -> None:
        super().__init__()
        config.validate()
        self.config = c = config
        self.dictionary = PrimitiveDictionary(
            c.num_atoms, c.channels, c.max_atom_len, c.alpha, use_length_mask=c.use_length_mask
        )
        if c.placement == "encoder":
            self.placement = PlacementEncoder(c.channels, c.num_atoms, c.encoder_hidden, c.init_rate)
        elif c.placement == "table":
            self.placement = PlacementTable(c.num_trajectories, c.num_atoms, c.length, c.init_rate)
        else:
            self.placement = None  # tiling: inferred, nothing to learn
        self.context_encoder = context_encoder(c)
        if c.flow_space == "sequence":  # L slots: a chain of atoms at least one step wide fits
            self.velocity = DenseVelocityNet(
                c.length,
                c.num_atoms + 1,
                c.dim,
                c.depth,
                c.heads,
                cond_dim=c.dim if c.cond_dim else 0,
                context_token=c.context_token,
            )
        else:
            self.velocity = VelocityNet(
                c.length,
                c.channels,
                c.max_atom_len,
                c.dim,
                c.depth,
                c.heads,
                cond_dim=c.dim if c.cond_dim else 0,
                time_tokens=c.time_tokens,
                context_token=c.context_token,
                hint=c.context_hint,
                self_condition=c.self_condition,
            )
        self.residual = (
            ResidualCorrection(c.channels, c.dim if c.cond_dim else 0, c.encoder_hidden)
            if c.residual
            else None
        )
        # training-only read-out of the trajectory from the context (context_probe)
        self.context_readout = nn.Linear(c.dim, c.channels * c.length) if c.context_probe else None

    # ----------------------------------------------------------------------------- input checks
    def check_inputs(
        self,
        x: Tensor | None = None,
        valid: Tensor | None = None,
        cond: Tensor | None = None,
        any_length: bool = False,
    ) -> None:
        """Raise ``ValueError`` naming the problem for a trajectory batch of the wrong kind.

        ``any_length`` accepts any timeline of at least ``max_atom_len`` steps: the dictionary side
        (placement encoder, synthesis) is convolutional in time; only the flow is tied to ``length``.
        """
        c = self.config
        min_length = c.max_atom_len if any_length else None
        check_batch(c, x, valid, cond, min_length=min_length, maker="the dictionary composes")

    # ----------------------------------------------------------------------------- dictionary side
    def onset_mask(self, valid: Tensor) -> Tensor:
        """``(B, 1, L)``: onsets allowed up to the last valid step of each trajectory."""
        steps = torch.arange(valid.shape[-1], device=valid.device)
        last = (valid * (steps + 1)).amax(-1, keepdim=True)
        return (steps < last)[:, None].to(torch.float32)

    def placement_logits(self, x: Tensor, valid: Tensor, index: Tensor | None = None) -> Tensor:
        """``(B, M, L)`` onset logits of the dictionary side."""
        if self.config.placement == "table":
            return self.placement(index)
        d = self.dictionary
        return self.placement(x, valid, d.effective_atoms(), d.length_masks())

    def infer_placement(
        self, x: Tensor, valid: Tensor | None = None, index: Tensor | None = None, sample: bool | None = None
    ) -> Tensor:
        """``R_dec``: binary onsets ``(B, M, L)`` that explain ``x`` (any ``L >= K`` unless a table):
        straight-through for the encoder and the table, constants for the tiling."""
        c = self.config
        self.check_inputs(x, valid, any_length=c.placement != "table")
        valid = (
            torch.ones(x.shape[0], x.shape[2], dtype=torch.bool, device=x.device) if valid is None else valid
        )
        if c.placement == "tiling":
            d = self.dictionary
            weights, e = step_weights(valid, c.energy.start), c.energy
            return tile(x, valid, d.effective_atoms(), d.integer_widths(), e.sparse, weights, e.geo)
        sample = self.training if sample is None else sample
        logits = self.placement_logits(x, valid, index)
        events = ONSET_DRAWS[c.onset_draw](logits, sample=sample) * self.onset_mask(valid)
        return one_per_onset(events, logits)

    def compose(self, events: Tensor) -> tuple[Tensor, Tensor]:
        """Synthesis ``D(R)``: trajectories ``(B, C, L)`` and the gate ``(B, M, K, L)`` of binary events."""
        d = self.dictionary
        g = gate(events, d.integer_widths(), d.length_masks(), self.config.null_weight)
        return synthesize(g, d.effective_atoms()), g

    def decode(self, events: Tensor, cond: Tensor | None = None) -> Tensor:
        """Trajectories ``(B, C, L)`` of binary placements: the synthesis ``D(R)``, plus the residual
        correction when the model has one (``cond`` ``(B, cond_dim)`` is its context)."""
        x, _ = self.compose(events)
        if self.residual is None:
            return x
        return x + self.residual(x, self.encode_context(cond))

    def energy(self, x: Tensor, valid: Tensor, events: Tensor) -> tuple[Tensor, dict[str, Tensor], Tensor]:
        """``Psi`` per trajectory, its terms and the synthesis, for binary events ``(B, M, L)``."""
        d = self.dictionary
        x_hat, g = self.compose(events)
        total, terms = legality_energy(
            x,
            valid,
            events,
            g,
            x_hat,
            d.effective_atoms(),
            d.integer_widths(),
            d.length_masks(),
            self.config.energy,
        )
        return total, terms, x_hat

    # ----------------------------------------------------------------------------- flow side
    @property
    def flow_rows(self) -> int:
        """Rows of the flow's points ``(B, rows, L)``: ``M`` onset rows, or ``M + 1`` atom ids per slot
        (``flow_space="sequence"``)."""
        return self.config.num_atoms + (self.config.flow_space == "sequence")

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
        """``dZ/dt`` at ``(z, t)``: the network's output, or the velocity its endpoint implies
        (``previous``: the self-conditioned network's previous endpoint estimate)."""
        return self.velocity_from(self.flow_head(z, t, h, drop, valid_len, previous), z, t)

    def velocity_from(self, out: Tensor, z: Tensor, t: Tensor) -> Tensor:
        """``dZ/dt`` from the network's raw output: itself, or ``(E[R | Z_t] - Z_t) / (1 - t)`` where
        the output gives ``E[R | Z_t]`` (:meth:`flow_endpoint`)."""
        if self.config.flow_output == "velocity" and self.config.flow_space == "placement":
            return out
        return (self.flow_endpoint(out, z, t) - z) / (1 - t).clamp(min=MIN_REMAINING).view(-1, 1, 1)

    def flow_endpoint(self, out: Tensor, z: Tensor, t: Tensor) -> Tensor:
        """``R_flow``, the clean endpoint the network's raw output gives at ``(z, t)``: ``Z_t + (1 - t)
        v`` of a velocity, the softmax of onset logits (``"posterior"``), the output (``"endpoint"``);
        with ``flow_space="sequence"``, the slots' softmax scaled to +-1."""
        if self.config.flow_space == "sequence":
            return sequence_endpoint(out)
        kind = self.config.flow_output
        if kind == "velocity":
            return endpoint(z, t, out)
        return onset_posterior(out) if kind == "posterior" else out

    def flow_head(
        self,
        z: Tensor,
        t: Tensor,
        h: Tensor | None,
        drop: Tensor | None = None,
        valid_len: Tensor | None = None,
        previous: Tensor | None = None,
    ) -> Tensor:
        """The velocity network's raw ``(B, M, L)`` output: velocities, onset logits or endpoints
        (``flow_output``); with ``flow_space="sequence"``, ``(B, M + 1, L)`` logits of each slot's atom."""
        if self.config.flow_space == "sequence":
            return self.velocity(z, t, h, drop, valid_len)
        d = self.dictionary
        hint = None
        if self.config.context_hint and h is not None:
            hint = self.context_match(h)
            if drop is not None:  # the null context carries no hint either
                hint = hint * (~drop).to(hint.dtype)[:, None, None]
        return self.velocity(z, t, d.soft_widths(), d.effective_atoms(), h, drop, valid_len, hint, previous)

    def sequence_events(self, scores: Tensor) -> Tensor:
        """The legal chains ``(B, M, L)`` of each slot's highest-scoring atom ("none" excluded), from
        ``(B, M + 1, L)`` logits or sampled points (``flow_space="sequence"``)."""
        m = self.config.num_atoms
        return sequence_chain(scores[:, :m].argmax(1), self.dictionary.integer_widths(), self.config.length)

    def known_sequence(self, known: Tensor, known_mask: Tensor) -> dict[str, Tensor]:
        """A placement's known onset columns (``known`` ``(B, M, L)`` with ``known_mask`` ``(B, 1, L)``,
        a prefix's events) as the sequence flow's known slots: the atoms of the events that start in
        those columns, in order, fix the first slots (``known`` and ``known_mask`` for
        :func:`sample_flow`)."""
        if known.shape[1:] != (self.config.num_atoms, self.config.length) or known_mask.shape[1] != 1:
            raise ValueError(
                f"known must be (B, M, L) = (B, {self.config.num_atoms}, {self.config.length}) placements with "
                f"known_mask (B, 1, L), got {tuple(known.shape)} and {tuple(known_mask.shape)}"
            )
        events = known * known_mask.to(known.dtype)
        ids = chain_sequence(events, self.config.length)
        fixed = torch.arange(self.config.length, device=known.device)[None] < events.sum((1, 2))[:, None]
        return {"known": sequence_points(ids, self.config.num_atoms), "known_mask": fixed[:, None]}

    def context_readout_trajectory(self, h: Tensor) -> Tensor:
        """``(B, C, L)``: the trajectory the read-out says from context features ``h`` (``context_probe``)."""
        return self.context_readout(h).view(h.shape[0], self.config.channels, self.config.length)

    def context_match(self, h: Tensor) -> Tensor:
        """``(B, M, L)``: per-step matching cost of atom ``j`` starting at step ``k`` against the
        read-out's trajectory (``context_hint``); the atoms enter as constants, so the hint never
        bends the dictionary."""
        d = self.dictionary
        read = self.context_readout_trajectory(h)
        inside = torch.ones(read.shape[0], read.shape[2], device=read.device)
        masks = d.length_masks().detach()
        return event_costs(read, inside, d.effective_atoms().detach(), masks, mean=True)

    def loss(
        self,
        x: Tensor,
        valid: Tensor | None = None,
        cond: Tensor | None = None,
        index: Tensor | None = None,
        noise: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """The joint objective per trajectory ``(B,)`` and its parts (each ``(B,)``, for logging).

        Args:
            x: ``(B, C, L)`` trajectories in the model's frame.
            valid: ``(B, L)`` booleans (default: all valid).
            cond: ``(B, cond_dim)`` context features, or None.
            index: ``(B,)`` trajectory ids, for ``placement="table"``.
            noise: ``(B, flow_rows, L)`` the flow's source draw ``Z_0`` of each trajectory (every one of
                its ``flow_draws``), already scaled, in place of a fresh ``sigma``-scaled draw: the coupling of
                best-of-K tuning (:meth:`lerobot_sfm.forecast.Forecaster.tune_best_of`).
        """
        c = self.config
        self.check_inputs(x, valid, cond)
        b = x.shape[0]
        valid = torch.ones(b, c.length, dtype=torch.bool, device=x.device) if valid is None else valid.bool()
        onsets = self.onset_mask(valid)
        r_dec = self.infer_placement(x, valid, index)
        psi_dec, terms, x_dec = self.energy(x, valid, r_dec)

        h = self.encode_context(cond)
        flow_target, ids = r_dec.detach() if c.detach_target else r_dec, None
        if c.flow_space == "sequence":  # the tiling's chain (constants) as its atom ids
            ids = chain_sequence(r_dec, c.length)
            flow_target = sequence_points(ids, c.num_atoms)
        # the flow's terms over flow_draws noise draws per trajectory, then averaged per trajectory
        draws = c.flow_draws
        check_source_noise(noise, flow_target.shape)
        target, x_draws, valid_draws, onsets_draws, h_draws, ids, noise = repeat_draws(
            draws, flow_target, x, valid, onsets, h, ids, noise
        )
        z0 = c.sigma * torch.randn_like(target) if noise is None else noise.to(target)
        t = shift_time(torch.rand(b * draws, device=x.device), c.time_shift)
        z_t, v_target = interpolate(z0, target, t)
        drop = torch.rand(b * draws, device=x.device) < c.p_uncond if h is not None else None
        valid_len = onsets_draws.sum((1, 2))
        previous = None
        if c.self_condition:
            previous = self_conditioning_input(
                lambda: self.flow_endpoint(self.flow_head(z_t, t, h_draws, drop, valid_len), z_t, t)
            )
        out = self.flow_head(z_t, t, h_draws, drop, valid_len, previous)
        if c.flow_space == "sequence":
            # the clean atom of every slot; R_flow: the chain of the most likely ones (no gradient
            # reaches the network through it, Psi(R_flow) trains the atoms)
            fm = F.cross_entropy(out, ids, reduction="none").mean(-1)
            r_flow = self.sequence_events(out)
        else:
            if c.flow_output == "posterior":
                fm = onset_cross_entropy(out, target, onsets_draws[:, 0]) / valid_len.clamp(min=1)
            else:
                v = self.velocity_from(out, z_t, t)
                fm = ((v - v_target) ** 2 * onsets_draws).sum((1, 2)) / (c.num_atoms * valid_len.clamp(min=1))
            r_end = self.flow_endpoint(out, z_t, t)
            r_flow = one_per_onset(binarize(r_end) * onsets_draws, r_end)
        psi_flow = self.energy(x_draws, valid_draws, r_flow)[0]
        fm, psi_flow = mean_over_draws(fm, draws), mean_over_draws(psi_flow, draws)
        loss = psi_dec + fm + c.beta * psi_flow
        parts = {f"psi_{k}": v for k, v in terms.items()}
        if self.residual is not None:
            composed = x_dec.detach()
            parts["residual"] = reconstruction(x, composed + self.residual(composed, h), valid)
            loss = loss + parts["residual"]
        if self.context_readout is not None and h is not None:
            parts["probe"] = reconstruction(x, self.context_readout_trajectory(h), valid)
            loss = loss + c.context_probe * parts["probe"]
        parts.update(psi_dec=psi_dec, flow=fm, psi_flow=psi_flow, events=r_dec.detach().sum((1, 2)))
        return loss, parts

    # ----------------------------------------------------------------------------- sampling
    def sample_placement(
        self,
        cond: Tensor | None = None,
        num_samples: int = 1,
        *,
        grad: bool = False,
        start: Tensor | None = None,
        start_weight: float = 0.0,
        continuity: float = 0.0,
        transition: Tensor | None = None,
        target: Tensor | None = None,
        target_weight: float = 0.0,
        each_step: bool = False,
        **options,
    ) -> Tensor:
        """Binary placements ``(B * num_samples, M, L)`` integrated from noise, thresholded at 0.5
        (with ``placement="tiling"``: the legal chain of events nearest the flow's endpoint).

        ``options`` are :func:`sample_flow`'s (``noise``, ``steps``, ``sampler``, ``guidance``,
        ``valid_len``, ``batch_size``, ``known``, ``known_mask``, ``temperature``); here ``known``
        ``(B, M, L)`` placements with ``known_mask`` ``(B, 1, L)`` fix those onset columns (for
        instance the events that explain an observed prefix); the flow fills in the rest around them.
        ``init`` ``(B * num_samples, M, L)`` placements guess each sample's chain (a retrieved
        future's, :meth:`infer_placement`), and the path starts from it at ``init_time``.

        The tiling's chain can also be priced by the legality energy's continuity, in squared model
        units per unit of distance from the endpoint: ``continuity`` times ``||b_e - a_e'||^2`` of
        neighbouring events (``Psi_geo``'s spatial term), and ``start_weight`` times ``||a_e - start||^2``
        of the first event, ``start`` ``(B, C)`` being where the trajectory is known to begin (a
        policy: where its previous chunk's plan has got to). ``target_weight`` times the chain's
        squared error ``sum ||target - D(R)||^2`` against a trajectory ``target`` ``(B, C, L)`` the
        chunk should say (a policy: the context read-out's, :meth:`context_readout_trajectory`)
        prices how far the composition lies from it, so a large weight gives the tiling of ``target``.
        ``transition`` ``(M, M)`` prices atom ``j'`` right after atom ``j`` on top of that: for instance
        the training chains' bigram prior ``-log P(j' | j)`` (:func:`lerobot_sfm.placement.chain_transitions`,
        :func:`lerobot_sfm.placement.bigram_costs`), times a weight.

        ``each_step`` (tiling) decodes the chain at every Euler step, not only at the end: each step
        heads for the legal chain nearest the flow's current endpoint (:func:`sample_flow`'s
        ``snap``), so the path stays among placements the dictionary side can produce.

        With ``flow_space="sequence"`` the flow samples the chain itself, as atom ids per slot
        (:meth:`sequence_events`), and the options that price a nearest chain are refused; ``known``
        placements fix the slots of the events that start in the known columns
        (:meth:`known_sequence`), so a prefix's chain stays and the flow continues it.

        ``grad`` keeps the gradients (a placement flow's tiling chain, a discrete search, has none):
        the thresholded events pass them straight through to the flow
        (:func:`lerobot_sfm.placement.binarize`; a sequence flow's argmax chain through its slots'
        probabilities, :func:`lerobot_sfm.placement.straight_through_sequence`), for training on
        the samples themselves (best-of-K tuning).
        """
        with torch.set_grad_enabled(grad):
            if grad and self.config.placement == "tiling" and self.config.flow_space != "sequence":
                raise ValueError(
                    "the tiling's chain is a discrete search with no gradient: grad=True needs "
                    "placement='encoder' (or 'table'), or flow_space='sequence'"
                )
            if start_weight < 0 or continuity < 0 or target_weight < 0:
                raise ValueError(
                    f"start_weight, continuity and target_weight must be >= 0, got {start_weight}, {continuity}, "
                    f"{target_weight}"
                )
            if (
                start_weight or continuity or target_weight or each_step or transition is not None
            ) and self.config.placement != "tiling":
                raise ValueError(
                    "start_weight, continuity, transition, target_weight and each_step decode the tiling's chain: use "
                    "placement='tiling'"
                )
            if target_weight and target is None:
                raise ValueError("target_weight prices the chain against a target trajectory: pass target")
            if self.config.flow_space == "sequence":
                if start_weight or continuity or target_weight or each_step or transition is not None:
                    raise ValueError(
                        "start_weight, continuity, transition, target_weight and each_step price the chain "
                        "nearest a placement flow's endpoint; flow_space='sequence' samples the chain itself: "
                        "leave them unset"
                    )
                if options.get("known") is not None and options.get("known_mask") is not None:
                    options = {**options, **self.known_sequence(options["known"], options["known_mask"])}
                if options.get("init") is not None:  # placements in, the flow's atom sequences out
                    init, m, length = options["init"], self.config.num_atoms, self.config.length
                    if init.dim() != 3 or init.shape[1:] != (m, length):
                        raise ValueError(
                            f"init must be (B * num_samples, M, L) = (N, {m}, {length}) placements, "
                            f"got {tuple(init.shape)}"
                        )
                    options = {**options, "init": sequence_points(chain_sequence(init, length), m)}
                with self.dictionary.frozen():
                    z1, inside = sample_flow(self, self.flow_rows, cond, num_samples, **options)
                    events = self.sequence_events(z1)
                    if grad:  # the chain's expected onsets cost a loop over the slots: only to train
                        widths = self.dictionary.integer_widths()
                        events = straight_through_sequence(events, z1, widths, self.config.sequence_gradient)
                    return events * inside  # the chain up to each valid_len
            if self.config.placement != "tiling":
                with self.dictionary.frozen():  # the atoms do not change between network steps
                    z1, onsets = sample_flow(self, self.dictionary.num_atoms, cond, num_samples, **options)
                return one_per_onset(binarize(z1) * onsets, z1)  # binarize: z1 > 0.5, straight-through
            with self.dictionary.frozen():
                d = self.dictionary
                atoms, widths = d.effective_atoms(), d.integer_widths()
                m = d.num_atoms
                if transition is not None and tuple(transition.shape) != (m, m):
                    raise ValueError(f"transition must be (M, M) = ({m}, {m}), got {tuple(transition.shape)}")
                if continuity:
                    geometric = continuity * continuity_costs(atoms, widths)
                    transition = geometric if transition is None else transition.to(atoms) + geometric
                batch = options.get("batch_size") or (cond.shape[0] if cond is not None else 1)
                first_gap = None
                if start is not None and start_weight:
                    if start.shape != (batch, self.config.channels):
                        raise ValueError(
                            f"start must be (B, {self.config.channels}), got {tuple(start.shape)}"
                        )
                    first = event_ends(atoms, widths)[0]  # (M, C)
                    gap = first[None] - start.to(atoms).repeat_interleave(num_samples, dim=0)[:, None]
                    first_gap = start_weight * gap.pow(2).sum(-1)  # (B * num_samples, M)
                target_cost = None
                if target_weight:
                    shape = (batch, self.config.channels, self.config.length)
                    if tuple(target.shape) != shape:
                        raise ValueError(f"target must be {shape}, got {tuple(target.shape)}")
                    target = target.to(atoms).repeat_interleave(num_samples, dim=0)
                    inside = torch.ones(target.shape[0], target.shape[2], device=target.device)
                    target_cost = target_weight * chain_event_costs(target, inside, atoms, widths)

                def nearest_chain(z: Tensor, inside: Tensor) -> Tensor:
                    # trained on chains only: the legal chain nearest z in squared distance
                    # (choosing event e changes ||R - z||^2 by 1 - 2 z[e])
                    cost = 1 - 2 * z
                    if target_cost is not None:
                        cost = cost + target_cost
                    if first_gap is not None:
                        cost = torch.cat([cost[:, :, :1] + first_gap[..., None], cost[:, :, 1:]], dim=2)
                    return best_chain(cost, inside[:, 0] > 0, widths, transition)

                snap = nearest_chain if each_step else None
                z1, onsets = sample_flow(self, d.num_atoms, cond, num_samples, snap=snap, **options)
                return nearest_chain(z1, onsets)

    def generate(
        self, cond: Tensor | None = None, num_samples: int = 1, grad: bool = False, **kwargs
    ) -> Tensor:
        """Sampled trajectories ``(B, num_samples, C, L)`` in the model's frame; ``grad``: with their
        gradients (:meth:`sample_placement`'s)."""
        with torch.set_grad_enabled(grad), self.dictionary.frozen():
            events = self.sample_placement(cond, num_samples, grad=grad, **kwargs)
            x = self.decode(events, None if cond is None else cond.repeat_interleave(num_samples, dim=0))
        return x.reshape(-1, num_samples, *x.shape[1:])

    @torch.no_grad()
    def decompose(self, events: Tensor) -> list[list[Event]]:
        """The events (atom, onset, length, owned steps) behind binary placements ``(B, M, L)``."""
        _, g = self.compose(events)
        return decompose(g, self.dictionary.integer_widths())

    # ----------------------------------------------------------------------------- pruning
    @torch.no_grad()
    def atom_usage(self, x: Tensor, valid: Tensor | None = None, index: Tensor | None = None) -> Tensor:
        """``(M,)`` steps owned by each atom over ``x``, with the deterministic placement."""
        events = self.infer_placement(x, valid, index, sample=False)
        _, g = self.compose(events)
        return g.sum((0, 2, 3))

    @torch.no_grad()
    def prune(self, usage: Tensor, min_fraction: float = 0.0) -> Tensor:
        """Remove atoms owning at most ``min_fraction`` of all owned steps; returns the keep mask.

        The placement flow's tokens have no per-atom parameters, so it serves the smaller set; the
        sequence flow's one-hot input and logit rows of the removed atoms are dropped.
        """
        keep = usage > min_fraction * usage.sum()
        self.dictionary.keep(keep)
        if self.placement is not None:
            self.placement.keep(keep)
        if self.config.flow_space == "sequence":
            rows = torch.cat([keep, keep.new_ones(1)])  # "none" stays
            net = self.velocity
            net.step_in.weight = nn.Parameter(net.step_in.weight[:, rows])
            net.head.weight = nn.Parameter(net.head.weight[rows])
            net.head.bias = nn.Parameter(net.head.bias[rows])
            net.step_in.in_features = net.head.out_features = int(rows.sum())
        self.config.num_atoms = int(keep.sum())
        return keep
