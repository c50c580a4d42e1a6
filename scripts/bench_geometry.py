"""Benchmark (part of B7): the geometry term, factorised against the literal double sum.

    python scripts/bench_geometry.py --out runs/geometry            # M 64..4096, L 16..256, batch 8
    python scripts/bench_geometry.py --out /tmp/geo --smoke         # seconds

Each case runs in a fresh subprocess, so its peak resident memory (``ru_maxrss``, minus the
process's baseline after the inputs are built) is its own. The literal double sum is run where it
finishes in reasonable time (``--literal-max-pairs``); elsewhere the row says so. Both forms are
timed on the same inputs, forward and backward, in the same run; the table reports the ratio.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path


def run_case(form: str, m: int, length: int, k: int, batch: int, repeats: int) -> dict:
    import torch

    from lerobot_sfm.energy import geometry, geometry_literal
    from lerobot_sfm.primitives import PrimitiveDictionary

    torch.manual_seed(0)
    torch.set_num_threads(1)
    d = PrimitiveDictionary(m, 2, k)
    p = (torch.rand(batch, m, length) < 2.0 / (m * k)).float().requires_grad_(True)
    fn = geometry if form == "factorised" else geometry_literal
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    value = None
    for _ in range(repeats):
        start = time.perf_counter()
        value = fn(p, d.effective_atoms(), d.integer_widths(), d.length_masks(), 0.1, 0.1).sum()
        value.backward()
        times.append(time.perf_counter() - start)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"seconds": min(times), "peak_mib": (peak - base) / 1024, "value": float(value)}


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--max-len", type=int, default=16, help="K, the longest atom")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument(
        "--literal-max-pairs", type=float, default=2e4, help="(L^2/2) pair iterations, at most"
    )
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--case", nargs=4, metavar=("FORM", "M", "L", "K"), help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.case:
        form, m, length, k = args.case[0], *map(int, args.case[1:])
        print(json.dumps(run_case(form, m, length, k, args.batch, args.repeats)))
        return 0

    grid = (
        [(64, 16), (256, 16)]
        if args.smoke
        else [(64, 16), (256, 64), (1024, 64), (4096, 64), (256, 256), (4096, 256)]
    )
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for m, length in grid:
        k = min(args.max_len, length)
        row = {"M": m, "L": length, "K": k, "batch": args.batch}
        for form in ("factorised", "literal"):
            if form == "literal" and length * length / 2 > args.literal_max_pairs:
                row[form] = None
                continue
            cmd = [
                sys.executable,
                __file__,
                "--out",
                str(args.out),
                "--batch",
                str(args.batch),
                "--repeats",
                str(args.repeats),
                "--case",
                form,
                str(m),
                str(length),
                str(k),
            ]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode < 0:
                row[form] = {"error": f"killed by signal {-done.returncode} (out of memory)"}
            elif done.returncode != 0:
                row[form] = {"error": done.stderr.strip().splitlines()[-1] if done.stderr else "failed"}
            else:
                row[form] = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(row, flush=True)

    lines = [
        "| M | L | K | factorised (s) | factorised peak (MiB) | literal (s) | literal peak (MiB) | literal / factorised time | values agree |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f, lit = r["factorised"], r["literal"]
        if lit is None or "error" in (lit or {}):
            why = "not run (too slow)" if lit is None else lit["error"]
            lines.append(
                f"| {r['M']} | {r['L']} | {r['K']} | {f['seconds']:.4f} | {f['peak_mib']:.0f} | {why} | | | |"
            )
        else:
            agree = abs(f["value"] - lit["value"]) <= 1e-4 * max(abs(lit["value"]), 1e-9)
            lines.append(
                f"| {r['M']} | {r['L']} | {r['K']} | {f['seconds']:.4f} | {f['peak_mib']:.0f} | {lit['seconds']:.4f} | "
                f"{lit['peak_mib']:.0f} | {lit['seconds'] / max(f['seconds'], 1e-9):.1f}x | {agree} |"
            )
    table = "\n".join(lines)
    print(f"\ngeometry term, forward + backward, batch {args.batch}, 1 thread:\n\n{table}")
    (args.out / "results.md").write_text(table + "\n")
    (args.out / "results.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
