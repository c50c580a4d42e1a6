"""The ``sfm`` command: ``sfm demo`` (the main job) and ``sfm plot`` (pictures of a library or of saved results)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields
from pathlib import Path


def _demo(args: argparse.Namespace) -> int:
    from .demo import DemoConfig, run, table

    overrides = {
        f.name: getattr(args, f.name) for f in fields(DemoConfig) if getattr(args, f.name, None) is not None
    }
    result = run(args.out, DemoConfig(**overrides), progress=not args.no_progress)
    print(
        f"\nLASA handwriting, {result['test_windows']} held-out test windows ({result['train_windows']} "
        f"training windows, {result['train_seconds']:.0f} s of training; guidance {result['guidance']} "
        f"chosen on {result['validation_windows']} validation windows):\n"
    )
    print(table(result))
    print(
        f"\nwrote {args.out}/library/ (safetensors + JSON), library.png, decomposition.png, forecasts.png, metrics.json"
    )
    return 0


def _library_source(source: str) -> str:
    """Where the library of ``source`` lives: a policy checkpoint keeps it in ``primitive_library/``.

    Accepts a library directory or Hub id (returned as is), a LeRobot ``pretrained_model`` folder, or
    a checkpoint folder holding ``pretrained_model/`` (``checkpoints/last``).
    """
    from .hub import LIBRARY_DIR

    path = Path(source)
    for candidate in (path / LIBRARY_DIR, path / "pretrained_model" / LIBRARY_DIR):
        if candidate.is_dir():
            return str(candidate)
    return source


def _plot(args: argparse.Namespace) -> int:
    from . import viz
    from .library import load_library

    source = Path(args.source)
    if source.is_file():  # a benchmark's --save-forecasts file: forecasts or real vs generated
        saved = viz.load_saved(source)
        out = args.out or ("generated.png" if saved["kind"] == "generation" else "forecasts.png")
        path = viz.plot_saved(saved, out, max_panels=args.panels, methods=args.methods, labels=args.labels)
    else:
        lib = load_library(_library_source(args.source))
        path = viz.plot_library(
            lib.effective_atoms, lib.integer_widths, args.out or "library.png", lib.frame, lib.usage
        )
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sfm", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo", help="fit a primitive library on LASA handwriting and forecast held-out demos"
    )
    demo.add_argument("--out", default="outputs/demo", help="output directory")
    demo.add_argument("--steps", type=int, help="training steps")
    demo.add_argument("--num-atoms", dest="num_atoms", type=int, help="dictionary size M")
    demo.add_argument("--frame", choices=["position", "displacement"])
    demo.add_argument("--seed", type=int)
    demo.add_argument("--no-progress", action="store_true", help="no progress bar")
    demo.set_defaults(func=_demo)
    plot = sub.add_parser(
        "plot",
        help="draw a primitive library (a directory, a Hub repo id, or a policy checkpoint folder) or a "
        "benchmark's saved forecasts (.npz from --save-forecasts)",
    )
    plot.add_argument(
        "source",
        metavar="SOURCE",
        help="library directory or Hub id; policy pretrained_model/ (or its checkpoint) folder; forecasts .npz",
    )
    plot.add_argument(
        "--out",
        help="PNG to write (default: library.png, forecasts.png or generated.png in the current folder)",
    )
    plot.add_argument("--panels", type=int, default=6, help="windows drawn from a forecasts file")
    plot.add_argument(
        "--methods",
        nargs="+",
        help="saved forecasts: which methods' sets to draw, in this order (default: all)",
    )
    plot.add_argument("--labels", nargs="+", help="saved forecasts: a name for each set drawn, in order")
    plot.set_defaults(func=_plot)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as err:  # bad input: say what is wrong, no traceback
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
