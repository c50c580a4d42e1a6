"""Command-line options that the B4 and B5 scripts share (B2, B3 and B6 share ``bench_eth_ucy``'s), and the
``--set field=value`` parser of the checkpoint diagnostics (``chunk_errors``, ``action_gaps``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_model_args(parser: argparse.ArgumentParser, batch_size: int) -> None:
    """Training length and the sizes of sfm and dense (unset: the script's preset)."""
    parser.add_argument("--steps", type=int, help="training steps per model (default 2000; --smoke 3)")
    parser.add_argument("--batch-size", type=int, default=batch_size)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--num-atoms", dest="num_atoms", type=int)
    parser.add_argument("--max-atom-len", dest="max_atom_len", type=int)
    parser.add_argument("--dim", type=int)
    parser.add_argument("--depth", type=int)
    parser.add_argument(
        "--flow-draws",
        dest="flow_draws",
        type=int,
        help="noise draws per trajectory in the flow's loss (default 1)",
    )


# The SFMConfig fields SFMPolicy reads each time it samples a chunk, so that a loaded policy's config
# can change them; guidance, sample_steps and the sizes are built into the model when it is made, and
# n_action_steps sets the action queue's length, so none of those is here.
INFERENCE_FIELDS = {
    "sample_temperature": float,
    "chunk_candidates": int,
    "chunk_select": str,
    "decode_start": float,
    "decode_continuity": float,
    "decode_readout": float,
}


def parse_settings(text: str) -> dict:
    """An argparse ``type`` for ``--set a=1,b=x``: ``{"a": 1.0, "b": "x"}`` over :data:`INFERENCE_FIELDS`,
    naming a field that is not one of them."""
    settings = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in INFERENCE_FIELDS:
            raise argparse.ArgumentTypeError(
                f"--set takes comma-separated field=value of {sorted(INFERENCE_FIELDS)}, got {item!r}"
            )
        settings[name] = INFERENCE_FIELDS[name](value.strip())
    return settings


MODEL_ARGS = ("num_atoms", "max_atom_len", "dim", "depth", "flow_draws")


def model_sizes(args: argparse.Namespace, preset: dict) -> dict:
    """``preset`` with each model option given on the command line (``add_model_args``) in its place."""
    return {**preset, **{k: getattr(args, k) for k in MODEL_ARGS if getattr(args, k) is not None}}


def add_run_args(
    parser: argparse.ArgumentParser, outputs: str, saved: str, smoke: str, seed: str | None = None
) -> None:
    """Seed, threads, the output folder (holding ``outputs``), ``--save-forecasts`` (writes ``saved``)."""
    parser.add_argument("--seed", type=int, default=0, help=seed)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", type=Path, required=True, help=f"folder for {outputs}")
    parser.add_argument(
        "--save-forecasts", action="store_true", help=f"also write {saved} (sfm plot draws it)"
    )
    parser.add_argument("--smoke", action="store_true", help=smoke)
    parser.add_argument("--no-progress", action="store_true")
