"""B1's evaluation columns for finished lerobot-eval runs: each one's mean best reward with its
standard error over the episodes, its best episode, its success rate (as ``bench_pusht.py``'s table).

    .venv/bin/python scripts/summarize_evals.py runs/b1_draws4/val_T1.0 runs/b1_draws4/val_T0.0

Each argument is a lerobot-eval ``--output_dir`` or the ``eval_info.json`` in it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench_pusht import eval_row, reward_cells


def summary(paths: list[Path]) -> str:
    lines = [
        "| evaluation | avg_max_reward (± s.e.) | best episode | pc_success | episodes |",
        "|---|---|---|---|---|",
    ]
    for path in paths:
        info = path / "eval_info.json" if path.is_dir() else path
        if not info.is_file():
            raise SystemExit(f"{info} does not exist: pass a lerobot-eval --output_dir or its eval_info.json")
        try:
            row = eval_row(info)
        except (ValueError, KeyError, TypeError) as err:  # a log, or another JSON, passed by a glob
            raise SystemExit(
                f"{info} is not a lerobot-eval eval_info.json ({type(err).__name__}: {err}): pass a "
                "lerobot-eval --output_dir or its eval_info.json"
            ) from None
        lines.append(f"| {path} | {reward_cells(row)} | {row['pc_success']:.1f} % | {row['n_episodes']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "evals", nargs="+", type=Path, help="lerobot-eval output folders or eval_info.json files"
    )
    print(summary(parser.parse_args(argv).evals))


if __name__ == "__main__":
    sys.exit(main())
