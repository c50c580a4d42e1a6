"""Benchmark B3: 3-D trajectories under the 3DMoTraj protocol, best-of-20 ADE / FDE, sfm against baselines.

    python scripts/bench_3d.py --out runs/b3                               # EuRoC V1_02 stand-in, 3000 steps
    python scripts/bench_3d.py --out runs/b3_3dmotraj --root path/to/3DMoTraj   # the real data, same protocol
    python scripts/bench_3d.py --out /tmp/b3 --smoke --work /tmp/b3_work   # seconds: tiny model, 4 windows

Data (``../shared/docs/BENCHMARKS.md`` B3): ``--root`` is a folder in the 3DMoTraj layout
(``<scenario>/{train,val,test}/*.txt``, tab-separated ``frame agent_id x y z``). Without it, the EuRoC
V1_02 ground-truth flight (``--csv``, default the shared copy) is converted once with
``lerobot_sfm.data.motraj3d.euroc_to_motraj3d`` (as ``scripts/convert_euroc.py`` does: 2 Hz, fragments
of ``--fragment-length`` points split 1:1:1 at random with ``--split-seed``) into
``<work>/euroc_v102_f<fragment>_p<phases>_s<seed>`` and reused while that folder exists. Windows:
8 observed + 12 predicted, stride 1, contiguous frames (frame step inferred per split). Per scenario:
train on ``train``, pick guidance on ``val``, report on ``test``; the average is over scenarios.
Methods, in the same run: constant velocity, sfm, dense (see ``bench_eth_ucy.py``). Errors are in the
data's units (metres for EuRoC).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import torch
from bench_eth_ucy import (
    METHODS,
    REPO,
    SMOKE_WINDOWS,
    add_common_args,
    average,
    protocol,
    run_method,
    scene_table,
    settings,
    subsample,
    write_outputs,
)

from lerobot_sfm.data.motraj3d import OBS, PRED, euroc_to_motraj3d, list_scenarios, motraj3d_windows


def add_data_args(p: argparse.ArgumentParser) -> None:
    """Where the 3-D windows come from (shared with ``bench_ablations.py``)."""
    p.add_argument("--root", type=Path, default=None, help="3DMoTraj-layout folder (default: EuRoC stand-in)")
    p.add_argument(
        "--scenarios", nargs="+", default=None, help="scenario folders under --root (default: all)"
    )
    p.add_argument("--work", type=Path, default=REPO / "runs" / "motraj3d", help="where the EuRoC copy goes")
    p.add_argument("--csv", type=Path, default=None, help="EuRoC ground-truth CSV (default: the shared copy)")
    p.add_argument("--fragment-length", type=int, default=28)
    p.add_argument("--phases", type=int, default=1, help="sub-sample time offsets per EuRoC fragment")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the 1:1:1 fragment split")


def prepare_root(args: argparse.Namespace) -> tuple[Path, list[str], str]:
    """The 3DMoTraj-layout root, its scenarios and a description of the source.

    The EuRoC conversion is written to a temporary folder and renamed into place, so two runs
    started together (the test suite, a benchmark) never read a half-written copy.
    """
    if args.root is not None:
        root, source = args.root, f"3DMoTraj layout at {args.root}"
    else:
        name = f"euroc_v102_f{args.fragment_length}_p{args.phases}_s{args.split_seed}"
        root = args.work / name
        source = f"EuRoC V1_02 at 2 Hz, fragments of {args.fragment_length}, {args.phases} phase(s), split seed {args.split_seed}"
        if not root.is_dir():
            tmp = args.work / f".{name}.tmp-{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            sizes = euroc_to_motraj3d(
                args.csv, tmp, fragment_length=args.fragment_length, seed=args.split_seed, phases=args.phases
            )
            try:
                tmp.rename(root)
                print(f"converted EuRoC into {root}: fragments per split {sizes}", flush=True)
            except OSError:  # another run converted it first
                shutil.rmtree(tmp, ignore_errors=True)
    scenarios = args.scenarios or list_scenarios(root)
    if not scenarios:
        raise SystemExit(f"no scenario folders (with train/val/test) under {root}")
    return root, scenarios, source


def load_scenario(root: Path, scenario: str, smoke: bool, val_windows: int) -> tuple:
    """Train, validation and test windows ``(W, 3, 20)`` of one scenario (a few of each under smoke)."""
    train, _ = motraj3d_windows(root, scenario, "train", OBS, PRED)
    val, _ = motraj3d_windows(root, scenario, "val", OBS, PRED)
    test, _ = motraj3d_windows(root, scenario, "test", OBS, PRED)
    limit = SMOKE_WINDOWS if smoke else None
    return train, subsample(val, limit or val_windows), subsample(test, limit)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_args(p)
    # B3's table compares sfm with constant velocity and dense (BENCHMARKS.md); the others are asked for by name
    p.add_argument("--methods", nargs="+", default=["constant velocity", "sfm", "dense"], choices=METHODS)
    add_common_args(p)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = settings(args)
    root, scenarios, source = prepare_root(args)

    rows = []
    for scenario in scenarios:
        train, val, test = load_scenario(root, scenario, args.smoke, args.val_windows)
        print(f"[{scenario}] train {len(train)}, val {len(val)}, test {len(test)} windows", flush=True)
        for method in args.methods:
            row = run_method(method, train, val, test, OBS, args, cfg, label=method, group=scenario)
            row.update(scenario=scenario, train_windows=len(train))
            rows.append(row)
            print(f"[{scenario}] {method}: ADE {row['ade']:.3f}, FDE {row['fde']:.3f}", flush=True)

    avg = average(rows, scenarios, "scenario")
    table = scene_table(rows, scenarios, "scenario", avg)
    result = {
        "benchmark": "B3 3-D trajectories (3DMoTraj protocol)",
        "protocol": protocol(
            args, cfg, root=str(root), source=source, scenarios=scenarios, obs=OBS, pred=PRED
        ),
        "results": rows,
        "average": avg,
    }
    write_outputs(args.out, result, table, f"3-D forecasting ({source}), best-of-{args.samples} ADE/FDE:")
    return 0


if __name__ == "__main__":
    sys.exit(main())
