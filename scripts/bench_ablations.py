"""Benchmark B6: ablations of sfm on B3's 3-D data, one table shaped like the paper's (ADE / FDE per row).

    python scripts/bench_ablations.py --out runs/b6                        # EuRoC V1_02 stand-in, 3000 steps
    python scripts/bench_ablations.py --out runs/b6 --root path/to/3DMoTraj --sizes N 2N 3N
    python scripts/bench_ablations.py --out /tmp/b6 --smoke --work /tmp/b6_work   # seconds
    python scripts/bench_ablations.py --out runs/b6 --rows 0 1 2 3 4 --reuse &    # two processes split
    python scripts/bench_ablations.py --out runs/b6 --rows 5 6 7 8 9 --reuse      # the rows; then the
    python scripts/bench_ablations.py --out runs/b6 --reuse                        # table, from them

Data and protocol are B3's (``bench_3d.py``: the same ``--root`` / ``--work`` options, 8 + 12 steps,
stride 1, best-of-20, guidance picked on ``val``, scored on ``test``); B6 may run on B2 or B3 and this
is B3, small enough to train every row. Rows, each trained from the same seed with B3's sfm settings
and one change:

- sfm default (``--frame``, by default the displacement frame, ``M = --num-atoms``);
- dictionary size ``M = N, 2N, 3N`` (``--sizes``; ``N`` is the paper's symbol for the number of
  training trajectories, here training windows; a plain integer is an absolute ``M``);
- without length mask (``use_length_mask=False``: every atom has length ``K``);
- without primitives (the dense flow, ``Forecaster(method="dense")``);
- without the geometry term (energy weight ``geo = 0``);
- detached flow target (``detach_target=True``);
- the other coordinate frame (position if the default is displacement, and vice versa);
- constant velocity, for reference.

The table reports the mean over scenarios (one for EuRoC); ``results.json`` has every scenario.
"""

from __future__ import annotations

import argparse
import sys

import torch
from bench_3d import add_data_args, load_scenario, prepare_root
from bench_eth_ucy import (
    SMOKE_WINDOWS,
    add_common_args,
    average,
    protocol,
    run_method,
    settings,
    write_outputs,
)

from lerobot_sfm.data.motraj3d import OBS, PRED
from lerobot_sfm.metrics import fde_ade_ratio


def atom_count(size: str, n: int) -> int:
    """``"3N"`` -> ``3 n``, ``"N"`` -> ``n``, ``"48"`` -> 48."""
    s = size.strip().upper()
    if s.endswith("N"):
        factor = s[:-1] or "1"
        return max(1, round(float(factor) * n))
    return int(s)


def variants(args: argparse.Namespace, cfg: dict, n: int) -> list[tuple[str, str, str, dict]]:
    """``(label, method, frame, config overrides)`` per row, for ``n`` training windows."""
    other = "position" if cfg["frame"] == "displacement" else "displacement"
    rows = [(f"sfm default ({cfg['frame']} frame)", "sfm", cfg["frame"], {})]
    for size in args.sizes:
        rows.append((f"M = {size.upper()}", "sfm", cfg["frame"], {"num_atoms": atom_count(size, n)}))
    rows += [
        ("without length mask", "sfm", cfg["frame"], {"use_length_mask": False}),
        ("without primitives (dense)", "dense", cfg["frame"], {}),
        ("without geometry term (geo = 0)", "sfm", cfg["frame"], {"energy": {"geo": 0.0}}),
        ("detached flow target", "sfm", cfg["frame"], {"detach_target": True}),
        (f"{other} frame", "sfm", other, {}),
        ("constant velocity (reference)", "constant velocity", cfg["frame"], {}),
    ]
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_args(p)
    p.add_argument("--sizes", nargs="+", default=["N", "2N", "3N"], help="dictionary sizes: kN or an integer")
    p.add_argument(
        "--rows",
        nargs="+",
        type=int,
        default=None,
        help="run only these rows (0-based, in the table's order): two processes with the same --out and "
        "--reuse split the table, and a last --reuse run without --rows tables every row",
    )
    add_common_args(p)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = settings(args)
    root, scenarios, source = prepare_root(args)

    rows = []
    for scenario in scenarios:
        train, val, test = load_scenario(root, scenario, args.smoke, args.val_windows)
        n = min(len(train), SMOKE_WINDOWS) if args.smoke else len(train)  # smoke: keep dictionaries tiny
        print(
            f"[{scenario}] train {len(train)} (N = {n}), val {len(val)}, test {len(test)} windows", flush=True
        )
        for i, (label, method, frame, overrides) in enumerate(variants(args, cfg, n)):
            if args.rows is not None and i not in args.rows:
                continue
            row = run_method(
                method, train, val, test, OBS, args, cfg, label, frame, group=scenario, **overrides
            )
            atoms = overrides.get("num_atoms", cfg["sfm"]["num_atoms"]) if method == "sfm" else None
            row.update(scenario=scenario, variant=i, frame=frame, overrides=overrides, num_atoms=atoms)
            row["train_windows"] = len(train)
            rows.append(row)
            print(f"[{scenario}] {label}: ADE {row['ade']:.3f}, FDE {row['fde']:.3f}", flush=True)

    # rows line up across scenarios by their first scenario's label (a size label's M depends on N)
    first_label = {r["variant"]: r["method"] for r in reversed(rows)}
    by_variant = average([{**r, "method": first_label[r["variant"]]} for r in rows], scenarios, "scenario")
    lines = ["| variant | M | ADE | FDE | FDE/ADE |", "|---|---|---|---|---|"]
    for label, m in by_variant.items():
        atoms = "/".join(
            dict.fromkeys(str(r["num_atoms"]) for r in rows if first_label[r["variant"]] == label)
        )
        atoms = "-" if atoms == "None" else atoms
        lines.append(
            f"| {label} | {atoms} | {m['ade']:.3f} | {m['fde']:.3f} | {fde_ade_ratio(m['fde'], m['ade']):.2f} |"
        )
    table = "\n".join(lines)
    result = {
        "benchmark": "B6 ablations (on B3 data)",
        "protocol": protocol(
            args,
            cfg,
            root=str(root),
            source=source,
            scenarios=scenarios,
            sizes=args.sizes,
            obs=OBS,
            pred=PRED,
        ),
        "results": rows,
        "average": by_variant,
    }
    title = f"Ablations on {source}, best-of-{args.samples} ADE/FDE, mean over {len(scenarios)} scenario(s):"
    write_outputs(args.out, result, table, title)
    return 0


if __name__ == "__main__":
    sys.exit(main())
