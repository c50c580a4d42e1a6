"""Convert the EuRoC MAV V1_02 ground-truth flight into the 3DMoTraj layout (the B3 3-D stand-in).

    python scripts/convert_euroc.py --out data/motraj3d                   # shared V102_groundtruth.csv
    python scripts/convert_euroc.py --csv path/to/data.csv --out /tmp/m3d --fragment-length 24 --seed 1

Resamples the 200 Hz positions to 2 Hz, cuts them into fragments of ``--fragment-length`` points, splits the
fragments 1:1:1 at random with ``--seed`` and writes ``<out>/<scenario>/{train,val,test}/<scenario>.txt``,
tab-separated ``frame agent_id x y z`` (one agent per fragment). Read it back with
``lerobot_sfm.data.motraj3d.motraj3d_windows(out, scenario, split)``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lerobot_sfm.data.motraj3d import euroc_to_motraj3d, motraj3d_windows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--csv", type=Path, default=None, help="EuRoC ground-truth CSV (default: the shared copy)")
    p.add_argument("--out", type=Path, required=True, help="output root of the 3DMoTraj layout")
    p.add_argument("--scenario", default="euroc_v102")
    p.add_argument("--hz", type=float, default=2.0)
    p.add_argument("--fragment-length", type=int, default=28)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--phases", type=int, default=1, help="sub-sample time offsets per fragment (extra agents)"
    )
    args = p.parse_args(argv)
    sizes = euroc_to_motraj3d(
        args.csv,
        args.out,
        args.scenario,
        hz=args.hz,
        fragment_length=args.fragment_length,
        seed=args.seed,
        phases=args.phases,
    )
    for split, n in sizes.items():
        w, _ = motraj3d_windows(args.out, args.scenario, split, frame_step=1)
        print(f"{split}: {n} fragments, {len(w)} windows of 20 points")
    print(f"wrote {args.out / args.scenario}")


if __name__ == "__main__":
    main()
