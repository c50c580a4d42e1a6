"""B5 diagnostics: how well an sfm model's placement flow knows the chains it was trained on, and what
flows trained alone on those chains (the dictionary frozen) generate.

    # a model saved by the B5 script, then this report on it
    python scripts/bench_unconditional.py --out runs/b5_saved --methods sfm-tiling-endpoint --frames goal --max-atom-len 16 --save-models
    python scripts/b5_flow_diagnostics.py runs/b5_saved/models/sfm-tiling-endpoint_goal.pt --out runs/b5_flow_diag
    # seconds: 3 LASA shapes, a tiny flow
    python scripts/b5_flow_diagnostics.py <model.pt> --out /tmp/diag --smoke

The model's tiling (``placement="tiling"``) gives every training trajectory one legal chain of
atoms under its final dictionary: the data its placement flow should generate. The report has one
row per flow:

- ``joint``: the model's own flow, trained jointly with the dictionary (whose chains moved as the
  atoms did);
- ``atoms`` / ``steps`` / ``sequence``: a fresh flow trained alone on the fixed chains for ``--steps`` steps (the
  model's batch size, learning rate and cosine decay, ``lerobot_sfm.train.fit``): ``atoms`` is the
  model's own network (one token per atom), ``steps`` one token per time step reading the ``M``
  onset channels (the dense ablation's network, ``DenseVelocityNet``, on placements), both with
  the model's flow-matching loss; ``sequence`` is :class:`lerobot_sfm.sequence.ChainSequenceFlow`,
  one token per atom of the chain's atom sequence, where every point decodes to a legal chain.

For each: ``recovered``, the share of training chains that one endpoint estimate from ``Z_t`` at
``t = 0.9`` (noise std 0.1 against onsets of 0.9) decodes to exactly (nearest legal chain); of its
samples, the share that equal a training chain and the mean of ``Z_1`` at the events of the chain
decoded from it (1: the flow lands on a chain; for ``sequence``, its endpoint's probability of each
slot's atom) and how many atoms of its chain's atom sequence differ from the nearest training
chain's (0: a training chain); and B5's JSD at 5, 10 and 20 % (the B5 script's
``score``: the same lengths and seeds as its rows; its ``reconstructions`` row is what a flow that
reproduced the chains would reach). Writes ``results.json`` and ``results.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from bench_args import package_versions
from bench_unconditional import (
    FRACTIONS,
    FRAMES,
    SMOKE_SHAPES,
    Frame,
    load_model,
    load_trajectories,
    pad,
    score,
)
from torch import Tensor, nn

from lerobot_sfm.dense import DenseVelocityNet
from lerobot_sfm.flow import interpolate
from lerobot_sfm.model import SFMModel, SFMModelConfig, sample_flow
from lerobot_sfm.placement import best_chain, chain_sequence, sequence_slots
from lerobot_sfm.sequence import ChainSequenceFlow, SequenceComposer, fit_chain_flow
from lerobot_sfm.train import fit

RECOVERY_T = 0.9
VARIANTS = ("atoms", "steps", "sequence")


class StepTokens(nn.Module):
    """A placement flow network with one token per time step over the ``M`` onset channels: the
    dense ablation's network on ``(B, M, L)`` placements, called as :class:`lerobot_sfm.flow.VelocityNet`."""

    def __init__(self, length: int, num_atoms: int, dim: int, depth: int, heads: int) -> None:
        super().__init__()
        self.net = DenseVelocityNet(length, num_atoms, dim, depth, heads)

    def forward(
        self,
        z_t,
        t,
        widths,
        effective_atoms,
        context=None,
        drop=None,
        valid_len=None,
        hint=None,
        previous=None,
    ):
        return self.net(z_t, t, None, None, valid_len)


def fresh_flow(model: SFMModel, variant: str) -> SFMModel:
    """A copy of ``model`` with its dictionary frozen and a newly initialised flow network."""
    flow = SFMModel(SFMModelConfig(**model.config.to_dict()))
    flow.dictionary.load_state_dict(model.dictionary.state_dict())
    flow.dictionary.requires_grad_(False)
    if variant == "steps":
        c = flow.config
        flow.velocity = StepTokens(c.length, c.num_atoms, c.dim, c.depth, c.heads)
    return flow


def train_flow(flow: SFMModel, chains: Tensor, steps: int, batch_size: int, lr: float, seed: int) -> float:
    """Fit ``flow``'s network to generate ``chains`` ``(N, M, L)`` (its flow-matching term alone); seconds."""
    c = flow.config
    gen = torch.Generator().manual_seed(seed + 1)
    full = torch.full((batch_size,), float(c.length))

    def loss_fn(step: int):
        r = chains[torch.randint(len(chains), (batch_size,), generator=gen)]
        z0 = c.sigma * torch.randn(r.shape, generator=gen)
        t = torch.rand(batch_size, generator=gen)
        z_t, target = interpolate(z0, r, t)
        v = flow.velocity_from(flow.flow_head(z_t, t, None, None, full), z_t, t)
        fm = ((v - target) ** 2).mean((1, 2))
        return fm, {"flow": fm}

    start = time.perf_counter()
    fit(flow, loss_fn, steps, lr=lr, progress=False, desc="flow")
    return time.perf_counter() - start


def nearest_chain(flow: SFMModel, z: Tensor, valid: Tensor) -> Tensor:
    """The legal chain nearest ``z`` ``(B, M, L)`` on the ``(B, L)`` valid steps: the rule of
    ``SFMModel.sample_placement`` with no extra prices (choosing event ``e`` changes ``||R - z||^2``
    by ``1 - 2 z[e]``)."""
    return best_chain(1 - 2 * z, valid, flow.dictionary.integer_widths())


@torch.no_grad()
def recovered(flow: SFMModel | SequenceComposer, chains: Tensor, seed: int) -> float:
    """Share of ``chains`` that one endpoint estimate at ``t = RECOVERY_T`` decodes to exactly."""
    flow.eval()
    gen = torch.Generator().manual_seed(seed)
    t = torch.full((len(chains),), RECOVERY_T)
    if isinstance(flow, SequenceComposer):
        seq = flow.flow
        decoded = seq.decode(seq.logits(seq.noisy(seq.encode(chains), t, gen), t))
        return float((decoded == chains).flatten(1).all(1).float().mean())
    c = flow.config
    z0 = c.sigma * torch.randn(chains.shape, generator=gen)
    z_t, _ = interpolate(z0, chains, t)
    r_hat = flow.flow_endpoint(
        flow.flow_head(z_t, t, None, None, torch.full_like(t, float(c.length))), z_t, t
    )
    inside = torch.ones(len(chains), c.length, dtype=torch.bool)
    decoded = nearest_chain(flow, r_hat, inside)
    return float((decoded == chains).flatten(1).all(1).float().mean())


@torch.no_grad()
def sample_stats(
    flow: SFMModel | SequenceComposer, chains: Tensor, samples: int, seed: int
) -> tuple[float, float, float]:
    """Of ``samples`` full-length samples: the share whose chain equals one of ``chains``, and the
    mean of the flow's endpoint ``Z_1`` at the events of the chain decoded from it (1 where the
    flow lands on a chain, lower the more the nearest chain is a guess; for the sequence flow, its
    endpoint's probability of each used slot's atom); and the mean number of atoms in which a
    sample's chain differs from the nearest of ``chains`` (slot by slot of their atom sequences)."""
    flow.eval()
    torch.manual_seed(seed)
    if isinstance(flow, SequenceComposer):
        seq = flow.flow
        z1 = seq.sample_points(samples)
        events = seq.decode(z1)
        # the endpoint's probability of each used slot's atom (the first events-many slots)
        chosen = ((z1[:, : seq.num_atoms] + 1) / 2).amax(1)
        used = torch.arange(seq.slots)[None] < events.sum((1, 2))[:, None]
        confidence = float(chosen[used].mean())
    else:
        z1, inside = sample_flow(flow, flow.dictionary.num_atoms, None, samples, batch_size=1)
        events = nearest_chain(flow, z1, inside[:, 0] > 0)
        confidence = float(z1[events > 0.5].mean())
    known = {tuple(row.flatten().nonzero().flatten().tolist()) for row in chains}
    memorised = sum(tuple(row.flatten().nonzero().flatten().tolist()) in known for row in events)
    # how far the new chains are from the data's: the atoms (slots of the chain's atom sequence)
    # in which each sample differs from its nearest training chain
    model = flow.model if isinstance(flow, SequenceComposer) else flow
    slots = sequence_slots(model.dictionary.integer_widths(), chains.shape[-1])
    seen, drawn = chain_sequence(chains, slots), chain_sequence(events, slots)
    nearest = (drawn[:, None] != seen[None]).sum(-1).amin(1).float().mean()
    return memorised / samples, confidence, float(nearest)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model", type=Path, help="an sfm model saved by bench_unconditional.py --save-models")
    parser.add_argument("--out", type=Path, required=True, help="folder for results.json and results.md")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument(
        "--steps", type=int, help="training steps of each fresh flow (default 2000; --smoke 3)"
    )
    parser.add_argument("--batch-size", type=int, default=32, help="as bench_unconditional.py's default")
    parser.add_argument("--lr", type=float, default=1e-3, help="as bench_unconditional.py's default")
    parser.add_argument("--shapes", nargs="+", help="LASA shapes (default: all 30; --smoke: 3)")
    parser.add_argument("--downsample", type=int, default=10, help="LASA: keep every n-th of 1000 points")
    parser.add_argument("--draws", type=int, help="draws per fraction (default 5; --smoke 2)")
    parser.add_argument("--bins", type=int, default=16, help="histogram bins per axis")
    parser.add_argument("--seed", type=int, default=0, help="the B5 run's --seed (its scoring seeds)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--smoke", action="store_true", help="3 LASA shapes, 3 training steps")
    args = parser.parse_args(argv)
    package_versions()  # the code and packages this run starts with (read once)
    torch.set_num_threads(args.threads)
    args.steps = args.steps or (3 if args.smoke else 2000)
    args.draws = args.draws or (2 if args.smoke else 5)
    if args.smoke and args.shapes is None:
        args.shapes = list(SMOKE_SHAPES)

    model, saved = load_model(args.model)
    if not isinstance(model, SFMModel) or model.config.placement != "tiling":
        raise SystemExit(
            f"{args.model} is not an sfm model with placement='tiling': these diagnostics read its chains"
        )
    if saved["frame"] not in FRAMES:
        raise SystemExit(f"{args.model} was trained in frame {saved['frame']!r}, not one of {FRAMES}")
    args.dataset = "lasa"
    real, source = load_trajectories(args)
    x, valid = pad(real)
    if x.shape[1:] != (model.config.channels, model.config.length):
        raise SystemExit(
            f"the data here are {tuple(x.shape[1:])} (channels, steps), the model's are "
            f"({model.config.channels}, {model.config.length}): pass the --shapes/--downsample the B5 run used"
        )
    frame = Frame(saved["frame"], x, valid)
    chains = model.infer_placement(frame.to_model(x, valid), valid, sample=False)
    lengths = valid.sum(-1)
    counts = [max(1, round(f * len(real))) for f in FRACTIONS]

    rows = []
    for name in ["joint", *args.variants]:
        flow, train_s = model, None
        if name != "joint":
            torch.manual_seed(args.seed)  # the fresh network's initial weights
            if name == "sequence":
                seq = ChainSequenceFlow.for_model(model)
                train_s = fit_chain_flow(seq, chains, args.steps, args.batch_size, args.lr, args.seed)
                flow = SequenceComposer(model, seq)
            else:
                flow = fresh_flow(model, name)
                train_s = train_flow(flow, chains, args.steps, args.batch_size, args.lr, args.seed)
        mean, std, _ = score(flow.eval(), real, lengths, frame, counts, args)
        found = recovered(flow, chains, args.seed)
        memorised, z1_on_chain, atoms_from_nearest = sample_stats(flow, chains, 2 * len(real), args.seed)
        row = {
            "flow": name,
            "recovered": found,
            "memorised": memorised,
            "z1_on_chain": z1_on_chain,
            "atoms_from_nearest": atoms_from_nearest,
            "jsd": mean,
            "jsd_std": std,
            "train_s": train_s,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)

    lines = [
        f"| flow | recovered at t = {RECOVERY_T} | samples equal to a training chain | Z_1 at the chain's events | atoms from the nearest training chain | "
        + " | ".join(f"JSD @ {f:.0%} (n={n})" for f, n in zip(FRACTIONS, counts, strict=True))
        + " | train s |",
        "|" + "---|" * (len(FRACTIONS) + 6),
    ]
    for r in rows:
        cells = " | ".join(f"{r['jsd'][str(f)]:.4f} ± {r['jsd_std'][str(f)]:.4f}" for f in FRACTIONS)
        t = "-" if r["train_s"] is None else f"{r['train_s']:.0f}"
        lines.append(
            f"| {r['flow']} | {r['recovered']:.2f} | {r['memorised']:.2f} | {r['z1_on_chain']:.2f} | "
            f"{r['atoms_from_nearest']:.1f} | {cells} | {t} |"
        )
    md = "\n".join(lines)
    if args.smoke:
        md += "\n(smoke run: 3 training steps; these numbers say nothing about the flows)"
    result = {
        "protocol": {
            "benchmark": "B5 diagnostics",
            "packages": package_versions(),
            "model": str(args.model),
            "method": saved["method"],
            "frame": saved["frame"],
            "source": source,
            "chains": len(chains),
            "events_per_chain": float(chains.sum((1, 2)).mean()),
            "steps": args.steps,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "draws": args.draws,
            "seed": args.seed,
            "smoke": args.smoke,
        },
        "rows": rows,
        "table": md,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "results.md").write_text(md + "\n")
    print(md)
    return result


if __name__ == "__main__":
    main()
