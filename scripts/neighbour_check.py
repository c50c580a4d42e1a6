"""Does a B2 forecaster read its neighbours? Its test scores with the real neighbours, with none.

A model saved by ``scripts/bench_eth_ucy.py --neighbours K`` (``<out>/models/<scene>__<method>.pt``)
is scored best-of-20 on its scene's test windows three ways, with the same noise: the agents
really around each window; no agent present (every slot NaN); and the neighbours of other windows
(a seeded shuffle), which keeps how crowded the scene is but breaks who is where. A model that
reads nothing of its neighbours scores the same three times::

    .venv/bin/python scripts/neighbour_check.py runs/b2_nb/models/zara1__dense.pt --scene zara1
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    from lerobot_sfm.data.eth_ucy import OBS
    from lerobot_sfm.forecast import Forecaster
    from lerobot_sfm.metrics import min_ade, min_fde

    sys.path.insert(0, str(REPO / "scripts"))
    from bench_eth_ucy import split_windows, subsample

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path, help="a Forecaster saved with neighbours > 0")
    p.add_argument("--scene", required=True)
    p.add_argument("--root", type=Path, default=REPO.parent / "shared" / "data" / "eth_ucy")
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--eval-batch", type=int, default=16)
    p.add_argument(
        "--seed", type=int, default=0, help="the bench's --seed (its test noise is seeded seed + 7)"
    )
    p.add_argument("--windows", type=int, default=None, help="at most this many test windows, evenly spread")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    forecaster, _ = Forecaster.load(args.model)
    if not forecaster.neighbours:
        raise SystemExit(f"{args.model} reads no neighbours (made without --neighbours): nothing to check")
    picked = json.loads((args.model.parent.parent / "rows" / f"{args.model.stem}.json").read_text())["row"]
    sampling = {"guidance": picked["guidance"], "temperature": picked.get("temperature") or 1.0}
    windows, around = split_windows(args.scene, "test", args.root, neighbours=forecaster.neighbours)
    windows, around = subsample(windows, args.windows, around)
    shuffle = torch.randperm(len(windows), generator=torch.Generator().manual_seed(0))
    ways = {"their neighbours": around, "none present": torch.full_like(around, float("nan"))}
    ways["another window's neighbours"] = around[shuffle]
    print(f"{args.model} on {args.scene}'s {len(windows)} test windows ({sampling}):")
    for name, given in ways.items():
        torch.manual_seed(args.seed + 7)  # as the bench scores its test windows
        ades, fdes = [], []
        for i in range(0, len(windows), args.eval_batch):
            part = windows[i : i + args.eval_batch]
            s = forecaster.predict(
                part[..., :OBS], args.samples, neighbours=given[i : i + args.eval_batch], **sampling
            )
            ades.append(min_ade(s, part[..., OBS:]))
            fdes.append(min_fde(s, part[..., OBS:]))
        print(
            f"  {name}: minADE {float(torch.cat(ades).mean()):.3f} m, minFDE {float(torch.cat(fdes).mean()):.3f} m"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
