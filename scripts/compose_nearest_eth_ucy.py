#!/usr/bin/env python
"""The nearest futures of B2's test prefixes, kept as they are and composed by a saved sfm model's
dictionary: how much of a forecast survives being said in the model's atoms.

Each of the 20 forecasts of ``NearestFutures`` (N neighbours, that pace floor, on the scene's
training windows) is appended to its observed prefix and composed by the model's own placement
(``Forecaster.reconstruct``: the placement inferred from the whole window, no residual correction),
and both sets are scored best-of-20 on the test windows::

    .venv/bin/python scripts/compose_nearest_eth_ucy.py --scene zara1 \\
        --model runs/b2_seq_pace/models/zara1__sfm.pt --neighbours 100 --pace-floor 0.4

``--nearest-row`` takes the lookup as a ``bench_eth_ucy.py`` row picked it instead (every setting it
picked, its k-means start and its run's training images), e.g.
``--nearest-row runs/b2_nearest_recent/rows/zara1__nearest_futures.json``.

It prints the two rows and the mean distance between each forecast and its composition
(``composition_miss_m``, metres a step); ``--out`` writes them as JSON too.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from bench_eth_ucy import REPO, lookup_of_row, lookup_picked, split_windows, subsample

from lerobot_sfm.data.eth_ucy import OBS, SCENES
from lerobot_sfm.forecast import Forecaster, NearestFutures
from lerobot_sfm.metrics import min_ade, min_fde


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=REPO.parent / "shared" / "data" / "eth_ucy")
    p.add_argument("--scene", required=True, choices=SCENES)
    p.add_argument("--model", type=Path, required=True, help="an sfm Forecaster saved by bench_eth_ucy.py")
    p.add_argument("--neighbours", type=int, default=400)
    p.add_argument("--pace-floor", type=float, default=0.4)
    p.add_argument(
        "--nearest-row",
        type=Path,
        help="a bench_eth_ucy.py nearest futures row (<out>/rows/<scene>__nearest_futures.json): "
        "the lookup as it picked it, instead of --neighbours and --pace-floor",
    )
    p.add_argument("--samples", type=int, default=20, help="K of best-of-K")
    p.add_argument("--windows", type=int, default=None, help="at most this many test windows (evenly spread)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    forecaster, _ = Forecaster.load(args.model)
    if forecaster.method != "sfm":
        raise SystemExit(f"{args.model} is a {forecaster.method} model: composing needs sfm's dictionary")
    train = split_windows(args.scene, "train", args.root)[0]
    test = subsample(split_windows(args.scene, "test", args.root)[0], args.windows)
    observed, future = test[..., :OBS], test[..., OBS:]
    if args.nearest_row is not None:
        nearest = lookup_of_row(args.nearest_row, train, OBS)
    else:
        nearest = NearestFutures(OBS, future.shape[-1], args.neighbours, args.pace_floor).fit(train)
    paths = nearest.predict(observed, args.samples)  # (W, K, C, T_pred)
    windows = torch.cat([observed[:, None].expand(-1, args.samples, -1, -1), paths], -1).flatten(0, 1)
    composed = torch.cat(
        [forecaster.reconstruct(windows[i : i + 4096])[0][..., OBS:] for i in range(0, len(windows), 4096)]
    ).view(paths.shape)
    rows = [
        {"forecasts": name, "ade": float(min_ade(s, future).mean()), "fde": float(min_fde(s, future).mean())}
        for name, s in (("nearest futures", paths), ("composed by the model", composed))
    ]
    result = {
        "scene": args.scene,
        "model": str(args.model),
        "nearest_row": None if args.nearest_row is None else str(args.nearest_row),
        **lookup_picked(nearest),
        "init": nearest.init,
        "windows": len(test),
        "rows": rows,
        "composition_miss_m": float((composed - paths).norm(dim=2).mean()),
    }
    for r in rows:
        print(f"{args.scene} {r['forecasts']}: minADE {r['ade']:.3f} m, minFDE {r['fde']:.3f} m")
    print(f"composition miss {result['composition_miss_m']:.3f} m a step ({len(test)} windows)")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
