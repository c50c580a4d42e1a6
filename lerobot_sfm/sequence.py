"""A flow on chains written as the sequences of their atoms, where every point is a legal chain.

The tiling (``placement="tiling"``) gives each trajectory one chain: events that start where the
previous one ends. On the ``M x L`` placement matrix a blend of two chains is no chain, and the
nearest-chain decoding has to guess; written as the sequence of its atoms
(:func:`lerobot_sfm.placement.chain_sequence`), a chain is ``S`` slots of one atom each, and the
atoms' widths put every event in its place (:func:`lerobot_sfm.placement.sequence_chain`), so
whatever atom each slot holds, the result is a legal chain. ``S = ceil(L / shortest width)``
slots always reach the end of the timeline.

:class:`ChainSequenceFlow` is a flow-matching model on those sequences: each slot's atom one-hot
over the ``M`` atoms and "none" (the padding after the chain's end), scaled to +-1 (as Analog Bits
scales bits, Chen, Zhang & Hinton 2022); the network (the dense ablation's transformer, slots for
time steps) gives the logits of the clean sequence from ``Z_t`` and is trained by cross-entropy
(continuous diffusion for categorical data, Dieleman et al. 2022); the Euler sampler heads for
their softmax, ``v = (x_hat - Z_t) / (1 - t)``, and the last step's logits give each slot its most
likely atom, "none" excluded. It is a second stage: fitted on the chains of a trained model's
final dictionary, held fixed (:func:`fit_chain_flow`), and :class:`SequenceComposer` composes its
samples with that dictionary.
"""

from __future__ import annotations

import time

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .flow import DenseVelocityNet, integrate, interpolate
from .placement import chain_sequence, sequence_chain, sequence_endpoint, sequence_points, sequence_slots
from .train import fit


class ChainSequenceFlow(nn.Module):
    """Flow matching on atom sequences of ``widths`` ``(M,)`` atoms chained over ``length`` steps."""

    def __init__(
        self,
        widths: Tensor,
        length: int,
        dim: int = 64,
        depth: int = 2,
        heads: int = 4,
        sigma: float = 1.0,
        sample_steps: int = 10,
    ) -> None:
        super().__init__()
        if sigma <= 0 or sample_steps < 1:
            raise ValueError(f"sigma must be > 0 and sample_steps >= 1, got {sigma} and {sample_steps}")
        w = widths.detach().round().long().clamp(min=1).cpu()
        self.register_buffer("widths", w)
        self.num_atoms, self.length = len(w), length
        self.sigma, self.sample_steps = sigma, sample_steps
        self.slots = sequence_slots(w, length)
        self.net = DenseVelocityNet(self.slots, self.num_atoms + 1, dim, depth, heads)

    @classmethod
    def for_model(cls, model) -> ChainSequenceFlow:
        """A flow for the chains of an :class:`lerobot_sfm.model.SFMModel`'s dictionary, with its
        network's sizes, source noise and Euler steps."""
        c = model.config
        return cls(
            model.dictionary.integer_widths(), c.length, c.dim, c.depth, c.heads, c.sigma, c.sample_steps
        )

    def encode(self, events: Tensor) -> Tensor:
        """Binary chains ``(B, M, L)`` to atom ids ``(B, S)`` ("none" = ``M`` after the last event)."""
        if events.shape[1:] != (self.num_atoms, self.length):
            raise ValueError(
                f"chains must be (B, M, L) = (B, {self.num_atoms}, {self.length}), got {tuple(events.shape)}"
            )
        return chain_sequence(events, self.slots)

    def points(self, ids: Tensor) -> Tensor:
        """Atom ids ``(B, S)`` to the flow's clean points ``(B, M + 1, S)`` in +-1."""
        return sequence_points(ids, self.num_atoms)

    def logits(self, z: Tensor, t: Tensor) -> Tensor:
        """The clean sequence's logits ``(B, M + 1, S)`` from ``Z_t``."""
        return self.net(z, t)

    def noisy(self, ids: Tensor, t: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``Z_t`` on the straight path from source noise to the sequences ``ids``."""
        x1 = self.points(ids)
        z0 = self.sigma * torch.randn(x1.shape, generator=generator, device=x1.device)
        return interpolate(z0, x1, t)[0]

    def loss(self, ids: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Per-sequence cross-entropy of the clean atoms given ``Z_t``, ``t ~ U(0, 1)``."""
        t = torch.rand(len(ids), generator=generator).to(ids.device)
        z_t = self.noisy(ids, t, generator)
        return F.cross_entropy(self.logits(z_t, t), ids, reduction="none").mean(-1)

    def decode(self, scores: Tensor) -> Tensor:
        """The legal chains ``(B, M, L)`` of each slot's highest-scoring atom ("none" excluded);
        ``scores`` ``(B, M + 1, S)`` are logits or the flow's sampled points."""
        return sequence_chain(scores[:, : self.num_atoms].argmax(1), self.widths, self.length)

    @torch.no_grad()
    def sample_points(self, n: int, temperature: float = 1.0, steps: int | None = None) -> Tensor:
        """``Z_1`` ``(n, M + 1, S)`` of ``n`` samples (``temperature``: the source noise's std in
        units of ``sigma``). The last Euler step lands on the endpoint it heads for, so ``Z_1`` is
        each slot's softmax scaled to +-1: ``(Z_1 + 1) / 2`` are the atoms' probabilities."""
        if temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {temperature}")
        z0 = (
            temperature
            * self.sigma
            * torch.randn(n, self.num_atoms + 1, self.slots, device=self.widths.device)
        )

        def velocity(z: Tensor, t: Tensor) -> Tensor:
            return (sequence_endpoint(self.logits(z, t)) - z) / (1 - t).view(
                -1, 1, 1
            )  # t < 1 at every Euler step

        return integrate(velocity, z0, steps or self.sample_steps)

    def sample(self, n: int, temperature: float = 1.0, steps: int | None = None) -> Tensor:
        """``n`` sampled legal chains ``(n, M, L)``."""
        return self.decode(self.sample_points(n, temperature, steps))


def fit_chain_flow(
    flow: ChainSequenceFlow,
    chains: Tensor,
    steps: int,
    batch_size: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
    progress: bool = False,
) -> float:
    """Fit ``flow`` to generate the binary chains ``chains`` ``(N, M, L)`` (batches drawn with
    replacement, :func:`lerobot_sfm.train.fit`'s schedule); returns wall seconds."""
    ids = flow.encode(chains)
    gen = torch.Generator().manual_seed(seed + 1)

    def loss_fn(step: int):
        ce = flow.loss(ids[torch.randint(len(ids), (batch_size,), generator=gen)], gen)
        return ce, {"flow": ce}

    start = time.perf_counter()
    fit(flow.net, loss_fn, steps, lr=lr, progress=progress, desc="sequence flow")
    return time.perf_counter() - start


class SequenceComposer(nn.Module):
    """An sfm model's dictionary composing the chains a :class:`ChainSequenceFlow` samples, called
    as :meth:`lerobot_sfm.model.SFMModel.generate` (unconditional)."""

    def __init__(self, model, flow: ChainSequenceFlow) -> None:
        super().__init__()
        self.model, self.flow = model, flow

    @torch.no_grad()
    def generate(
        self,
        cond: Tensor | None = None,
        num_samples: int = 1,
        batch_size: int | None = None,
        valid_len: Tensor | None = None,
        temperature: float = 1.0,
        steps: int | None = None,
    ) -> Tensor:
        """Trajectories ``(B, num_samples, C, L)`` in the model's frame. Every chain covers the
        whole timeline and the flow does not read a length, so ``valid_len`` (accepted for
        :meth:`SFMModel.generate`'s call) changes nothing: fit the flow on chains of one length."""
        if cond is not None:
            raise ValueError("the sequence flow is unconditional: pass cond=None")
        b = batch_size or 1
        x = self.model.decode(self.flow.sample(b * num_samples, temperature, steps))
        return x.reshape(b, num_samples, *x.shape[1:])
