"""Saved B2 forecasters side by side: each one's best-of-20 draws on the same test windows, one picture.

Models saved by ``scripts/bench_eth_ucy.py`` (``<out>/models/<scene>__<method>[.tuned].pt``) of one
scene, drawn on the test windows where the first model's minADE is largest (or, with ``--spread``, on
evenly spread ones), each model's draws in its own colour so their spreads can be compared::

    .venv/bin/python scripts/plot_b2_forecasts.py runs/b2_tune/eth/models/eth__sfm{,.tuned}.pt \\
        --scene eth --out docs/img/b2_eth_tuned.png

``--nearest N FLOOR`` draws the ``nearest futures`` baseline beside them (``NearestFutures`` with N
neighbours and that pace floor, on the scene's training windows), last; ``--init-time T ...`` (one
per model, 0: from noise) starts each model's draws at flow time T from that baseline's forecasts
(``Forecaster.predict(init=...)``, as ``bench_eth_ucy.py --from-nearest`` samples)::

    .venv/bin/python scripts/plot_b2_forecasts.py runs/b2_seq_heading_pace/models/zara1__sfm.pt{,} \
        --nearest 100 0.4 --init-time 0 0.9 --scene zara1 --spread --out docs/img/b2_zara1_from_nearest.png

``--nearest-row <out>/rows/<scene>__nearest_futures.json`` draws the lookup as that
``bench_eth_ucy.py`` row picked it instead (every setting, its k-means start, its run's training images).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    from bench_eth_ucy import lookup_of_row

    from lerobot_sfm import viz
    from lerobot_sfm.data.eth_ucy import FRAME_STEP, OBS, PRED, read_eth_ucy, tracks_to_windows
    from lerobot_sfm.forecast import Forecaster, NearestFutures
    from lerobot_sfm.metrics import min_ade

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("models", type=Path, nargs="+", help="Forecasters saved by bench_eth_ucy.py")
    p.add_argument("--scene", required=True)
    p.add_argument("--root", type=Path, default=REPO.parent / "shared" / "data" / "eth_ucy")
    p.add_argument("--out", type=Path, required=True, help="the picture (.png)")
    p.add_argument("--panels", type=int, default=5, help="windows drawn")
    p.add_argument("--spread", action="store_true", help="evenly spread windows instead of the hardest")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--labels", nargs="+", help="one legend name per model (default: the file names)")
    p.add_argument(
        "--nearest",
        nargs=2,
        metavar=("N", "FLOOR"),
        help="also draw the nearest futures baseline with N neighbours and this pace floor (last)",
    )
    p.add_argument(
        "--nearest-row",
        type=Path,
        help="as --nearest, the lookup as this bench_eth_ucy.py row picked it (<out>/rows/<scene>__nearest_futures.json)",
    )
    p.add_argument(
        "--init-time",
        type=float,
        nargs="+",
        help="one per model: start its draws at this flow time from the --nearest forecasts (0: from noise)",
    )
    args = p.parse_args(argv)
    if args.nearest and args.nearest_row:
        raise SystemExit("--nearest and --nearest-row both name the lookup to draw: pass one")
    lookup = bool(args.nearest or args.nearest_row)
    init_times = args.init_time or [0.0] * len(args.models)
    if len(init_times) != len(args.models) or not all(0 <= t < 1 for t in init_times):
        raise SystemExit(
            f"--init-time needs one time in [0, 1) per model ({len(args.models)}), got {init_times}"
        )
    if any(init_times) and not lookup:
        raise SystemExit(
            "--init-time starts the draws from the nearest futures' forecasts: pass --nearest N FLOOR "
            "or --nearest-row"
        )
    names = [path.name for path in args.models] + (["nearest futures"] if lookup else [])
    labels = args.labels or names
    if len(labels) != len(names):
        raise SystemExit(f"--labels names {len(labels)} models, but {len(names)} are drawn: one name each")

    def windows_of(split: str) -> torch.Tensor:
        return tracks_to_windows(read_eth_ucy(args.scene, split, args.root), OBS + PRED, 1, FRAME_STEP)[0]

    windows = windows_of("test")
    observed, future = windows[..., :OBS], windows[..., OBS:]
    loaded = []
    for path in args.models:
        forecaster, _ = Forecaster.load(path)
        if forecaster.neighbours:
            raise SystemExit(f"{path} reads neighbours: this picture draws forecasters without them")
        loaded.append((path, forecaster))
    if args.nearest_row:
        loaded.append(("nearest futures", lookup_of_row(args.nearest_row, windows_of("train"), OBS)))
    elif args.nearest:
        n, floor = int(args.nearest[0]), float(args.nearest[1])
        loaded.append(("nearest futures", NearestFutures(OBS, PRED, n, floor).fit(windows_of("train"))))
    if args.spread:
        pick = torch.linspace(0, len(windows) - 1, args.panels).long()
    else:  # the first model's worst windows: where a change of sampler has the most to show
        torch.manual_seed(args.seed)
        first = torch.cat(
            [loaded[0][1].predict(observed[i : i + 64], 20) for i in range(0, len(windows), 64)]
        )
        pick = min_ade(first, future).argsort(descending=True)[: args.panels]
    drawn = {}
    guesses = loaded[-1][1].predict(observed[pick], 20) if lookup else None
    for i, ((path, forecaster), label) in enumerate(zip(loaded, labels, strict=True)):
        torch.manual_seed(args.seed)
        t0 = init_times[i] if i < len(init_times) else 0.0  # the baseline itself samples nothing
        init = dict(init=guesses, init_time=t0) if t0 else {}
        draws = forecaster.predict(observed[pick], 20, **init)
        score = float(min_ade(draws, future[pick]).mean())
        drawn[f"{i + 1}: {label} ({score:.2f} m)"] = draws
        print(f"{path}: minADE {score:.3f} m on the {len(pick)} windows drawn", flush=True)
    title = f"{args.scene}: 20 draws of each model (minADE on these windows)"
    viz.plot_forecasts(observed[pick], future[pick], drawn, args.out, max_panels=args.panels, title=title)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
