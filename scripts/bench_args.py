"""Command-line options that the B4 and B5 scripts share (B2, B3 and B6 share ``bench_eth_ucy``'s), the
``--set field=value`` parser of the checkpoint diagnostics (``chunk_errors``, ``action_gaps``), and
what every benchmark's ``results.json`` records of the code and packages it ran on."""

from __future__ import annotations

import argparse
import functools
import importlib.metadata
import platform
import subprocess
from pathlib import Path

# the packages that decide a training's and an evaluation's numbers: a fresh install within
# pyproject.toml's ranges moved B1's config from 0.360 to 0.307 (docs/benchmarks.md), so every run
# says what it ran on
RECORDED_PACKAGES = ("torch", "lerobot", "gym-pusht", "pymunk", "gymnasium", "numpy", "datasets", "pyarrow")
REPO = Path(__file__).resolve().parents[1]


def package_versions() -> dict[str, str]:
    """Python's and :data:`RECORDED_PACKAGES`' installed versions ("not installed" where absent), and
    ``commit``: the checkout's git commit, with ``+changes`` when tracked files differ from it.

    Read once per process, at the first call, which every script makes as it starts: a run records
    the code it loaded, not what the checkout holds when it ends hours later."""
    return dict(_versions_at_start())


@functools.cache
def _versions_at_start() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in RECORDED_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    versions["commit"] = git_commit()
    return versions


def git_commit() -> str:
    """``HEAD``'s hash (``+changes`` if tracked files are modified), or why there is none."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout, or git is missing)"
    return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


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
    parser.add_argument(
        "--time-shift",
        dest="time_shift",
        type=float,
        help="move the flow's training times and sampling steps towards the noise (>1) or the data (<1), "
        "sfm and dense alike (lerobot_sfm.flow.shift_time; default 1: uniform)",
    )
    parser.add_argument(
        "--self-condition",
        dest="self_condition",
        action="store_true",
        default=None,
        help="the flow network also reads its own previous endpoint estimate, sfm and dense alike "
        "(Analog Bits' self-conditioning: SFMModelConfig.self_condition; default off)",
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


MODEL_ARGS = ("num_atoms", "max_atom_len", "dim", "depth", "flow_draws", "time_shift", "self_condition")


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
