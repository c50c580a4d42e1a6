#!/usr/bin/env python
"""Score forecasters saved by ``bench_eth_ucy.py`` (``<out>/models/*.pt``, fitted, ``.tuned.pt`` or the
``.step<N>.pt`` snapshots of ``--snapshot-every``) on one scene's test windows (``--split val``: its
validation windows) at the sampling settings given, with no validation pick and no training:
every combination of ``--sample-steps`` (default: the model's own), ``--guidance`` and
``--temperature`` is one row of best-of-``--samples`` minADE/minFDE and of how far the samples
fan out at the horizon (``endpoint_spread``: mean distance of their final positions from their
centroid, metres).

The draws are seeded as ``bench_eth_ucy.py`` seeds its test evaluation (``--seed`` + 7, chunks of
``--eval-batch``), so a model scored at its row's guidance, temperature and steps gives that row's
numbers again (and, with ``--split val --windows 256``, the validation scores it picked its setting
by). What it is for: to ask whether a row moved because of its model or because of how it was
sampled (fewer Euler steps, another temperature than validation picked), and how a fit's
snapshots score along the way.

    .venv/bin/python scripts/rescore_eth_ucy.py --scene hotel \\
        --model runs/b2/models/hotel__sfm.pt --sample-steps 10 2 --temperature 1.0 1.5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from bench_eth_ucy import REPO, best_of, split_windows, subsample

from lerobot_sfm.data.eth_ucy import OBS, SCENES
from lerobot_sfm.forecast import Forecaster


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=REPO.parent / "shared" / "data" / "eth_ucy")
    p.add_argument("--scene", required=True, choices=SCENES)
    p.add_argument(
        "--model", type=Path, nargs="+", required=True, help="Forecaster files saved by bench_eth_ucy.py"
    )
    p.add_argument(
        "--sample-steps", type=int, nargs="+", default=None, help="Euler steps (default: the model's)"
    )
    p.add_argument("--guidance", type=float, nargs="+", default=[1.0])
    p.add_argument("--temperature", type=float, nargs="+", default=[1.0])
    p.add_argument("--samples", type=int, default=20, help="K of best-of-K")
    p.add_argument("--eval-batch", type=int, default=16, help="windows per sampling chunk (as the row's run)")
    p.add_argument("--seed", type=int, default=0, help="the row's --seed (its test draws use seed + 7)")
    p.add_argument("--social-gan", action="store_true", help="Social-GAN's windows (as the row's run)")
    p.add_argument(
        "--split",
        choices=("test", "val"),
        default="test",
        help="the windows scored: test, or val (with --windows 256, the ones the row's run picked its setting on)",
    )
    p.add_argument(
        "--windows", type=int, default=None, help="at most this many windows of --split (evenly spread)"
    )
    p.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    for path in args.model:
        if not path.is_file():
            p.error(f"no saved model at {path}: pass a .pt file from a bench_eth_ucy.py run's <out>/models")
    if args.sample_steps is not None and min(args.sample_steps) < 1:
        p.error(f"--sample-steps must be >= 1, got {args.sample_steps}")

    rows, around = [], {}
    for path in args.model:
        forecaster, _ = Forecaster.load(path)
        k = forecaster.neighbours
        if k not in around:  # the --split windows, with the neighbours this model reads
            windows, near = split_windows(args.scene, args.split, args.root, args.social_gan, k)
            around[k] = subsample(windows, args.windows, near)
        windows, near = around[k]
        own = forecaster.config.sample_steps
        for steps in args.sample_steps or [own]:
            forecaster.config.sample_steps = steps
            for g in args.guidance:
                for t in args.temperature:
                    a, f, _, spread = best_of(
                        forecaster,
                        windows,
                        OBS,
                        args.samples,
                        args.eval_batch,
                        args.seed + 7,
                        g,
                        not args.no_progress,
                        f"{path.name}, {steps} steps, guidance {g}, temperature {t}",
                        temperature=t,
                        neighbours=near,
                    )
                    r = dict(
                        model=str(path),
                        sample_steps=steps,
                        guidance=g,
                        temperature=t,
                        ade=a.mean().item(),
                        fde=f.mean().item(),
                        spread_m=spread.mean().item(),
                        split=args.split,
                        windows=len(windows),
                    )
                    rows.append(r)
                    print(
                        f"{path}: {steps} steps, guidance {g}, temperature {t}: minADE {r['ade']:.3f}, minFDE {r['fde']:.3f}, spread {r['spread_m']:.3f}",
                        flush=True,
                    )

    lines = [
        f"{args.scene}, best-of-{args.samples} (m), {rows[0]['windows']} {args.split} windows",
        "",
        "| model | Euler steps | guidance | temperature | minADE/minFDE | spread at the horizon |",
        "|---|---|---|---|---|---|",
    ]
    lines += [
        f"| `{r['model']}` | {r['sample_steps']} | {r['guidance']} | {r['temperature']} | {r['ade']:.3f}/{r['fde']:.3f} | {r['spread_m']:.3f} |"
        for r in rows
    ]
    print("\n".join(lines))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps({"scene": args.scene, "samples": args.samples, "rows": rows}, indent=2) + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
