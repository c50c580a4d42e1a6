"""Benchmark B4 (docs/BENCHMARKS.md): forecasting windows of a LeRobotDataset (or RLDS) feature.

    # PushT agent x, y (data/pusht_sfm, converted by scripts/convert_pusht.py), pixels
    python scripts/bench_lerobot_windows.py --out runs/b4_pusht
    # the SO-101 recording: joint positions, then the actions (no videos needed)
    python scripts/bench_lerobot_windows.py --root ../shared/data/lerobot_v3_so101 --repo-id local/so101 \\
        --feature observation.state --out runs/b4_so101_state
    python scripts/bench_lerobot_windows.py --root ../shared/data/lerobot_v3_so101 --repo-id local/so101 \\
        --feature action --out runs/b4_so101_action
    # a Hub dataset, where the Hub is reachable
    python scripts/bench_lerobot_windows.py --repo-id lerobot/pusht --feature observation.state --out runs/b4_hub
    # Open X / RLDS (BridgeData V2 debug shards: 10-step episodes, so 4 observed + 6 predicted), metres
    python scripts/bench_lerobot_windows.py --rlds ../shared/data/bridge_debug --obs 4 --pred 6 --out runs/b4_bridge
    # a few seconds: tiny models, 3 training steps; the numbers say nothing about the methods
    python scripts/bench_lerobot_windows.py --root ../shared/data/lerobot_v3_so101 --out /tmp/b4smoke --smoke

Protocol. Every episode's feature track ``(C, T_i)`` (``--channels`` selects coordinates) is cut into
non-overlapping windows of ``obs + pred`` steps (default 8 + 12; stride = window length, so no step is
scored twice); episodes, not windows, are split 8:1:1 into train/validation/test with ``--seed``
(so no episode leaks across splits; with fewer than 10 episodes validation and test still get one
each). Methods, in the same run on the same windows: constant velocity (deterministic), sfm
(``Forecaster``) and the dense flow-matching ablation (``Forecaster(method="dense")``, the same
network generating coordinates instead of placements). The guidance scale of sfm and dense is
picked from ``--guidance`` by validation minADE, never on test. Metrics on the test windows, in
the feature's own units (pixels for PushT, the robot's joint units for SO-101, metres for the
Bridge end-effector xyz): ADE / FDE of one deterministic sample (``Z_0 = 0``), and best-of-``K``
minADE / minFDE (``K = --samples``, 20; the minimum over samples taken separately for ADE and FDE,
the LED/MoFlow convention), each with its FDE/ADE ratio. Constant velocity is deterministic: its
best-of-K equals its single forecast. Training time is reported as a ratio to sfm's.

RLDS (``--rlds DIR``, a TFDS dataset folder with ``features.json`` or a folder above one): episodes
of every split found (``--rlds-splits``) are pooled and split by episode as above; the feature is
``--rlds-feature`` (default ``steps/observation/state``) and ``--channels`` defaults to ``0:3``,
the end-effector xyz of Open X state vectors (the rest are angles and the gripper, other units).

Writes ``results.json``, ``results.md`` and ``forecasts.png`` under ``--out``; ``--save-forecasts``
also writes ``forecasts.npz`` (every test window: prefix, truth, each method's forecasts; format in
``lerobot_sfm/viz.py``), which ``sfm plot <out>/forecasts.npz`` draws again.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import fields
from pathlib import Path

import torch
from bench_args import add_model_args, add_run_args, model_sizes, package_versions

from lerobot_sfm import viz
from lerobot_sfm.data.windows import make_windows, split_tracks
from lerobot_sfm.dense import DenseFlowConfig
from lerobot_sfm.forecast import Forecaster, constant_velocity
from lerobot_sfm.metrics import ade, fde, fde_ade_ratio, min_ade, min_fde

REPO = Path(__file__).resolve().parents[1]

METHODS = ("constant velocity", "sfm", "dense")
DEFAULT_ROOT = REPO / "data" / "pusht_sfm"
# model sizes of the full run (the LASA demo's, which trains in minutes on 2 cores) and of --smoke
MODEL = {"num_atoms": 32, "max_atom_len": 8, "dim": 64, "depth": 2}
SMOKE_MODEL = {
    "num_atoms": 8,
    "max_atom_len": 4,
    "dim": 16,
    "depth": 1,
    "heads": 2,
    "context_hidden": 32,
    "sample_steps": 2,
}


# ------------------------------------------------------------------------------ data


def parse_channels(text: str | None, channels: int) -> list[int]:
    """``"0:3"`` (a slice) or ``"0,2,5"`` (a list) to channel indices; None keeps all."""
    if text is None:
        return list(range(channels))
    if ":" in text:
        lo, _, hi = text.partition(":")
        index = list(range(channels))[slice(int(lo) if lo else None, int(hi) if hi else None)]
    else:
        index = [int(c) for c in text.split(",") if c.strip()]
    bad = [c for c in index if not 0 <= c < channels]
    if not index or bad:
        raise SystemExit(
            f"--channels {text!r} selects {index or 'nothing'}; the feature has {channels} channels"
        )
    return index


def rlds_dataset_dir(path: Path) -> Path:
    """The TFDS folder (with ``features.json``) at or below ``path``."""
    if (path / "features.json").is_file():
        return path
    found = sorted(p.parent for p in path.rglob("features.json"))
    if len(found) != 1:
        raise SystemExit(
            f"--rlds {path}: expected one TFDS dataset folder (with features.json) at or below it, "
            f"found {len(found)}{': ' + ', '.join(map(str, found)) if found else ''}"
        )
    return found[0]


def load_tracks(args) -> tuple[list[torch.Tensor], dict]:
    """Per-episode ``(C, T_i)`` float32 tracks of the chosen feature and channels, and where they came from."""
    if args.rlds is not None:
        from lerobot_sfm.data.rlds import rlds_tracks, tfrecord_files

        directory = rlds_dataset_dir(Path(args.rlds))
        splits = args.rlds_splits
        if splits is None:  # every split with shards, e.g. train and val
            names = {p.name.split(".tfrecord")[0].rsplit("-", 1)[-1] for p in directory.glob("*.tfrecord*")}
            splits = sorted(names)
        tracks = []
        for split in splits:
            tfrecord_files(directory, split)  # a clear error for a split without shards
            tracks += [torch.from_numpy(t) for t in rlds_tracks(directory, args.rlds_feature, split)]
        source = {"rlds": str(directory), "splits": splits, "feature": args.rlds_feature, "names": None}
        channels_default = "0:3"
    else:
        from lerobot_sfm.data.lerobot_features import load_lerobot_tracks

        where = args.root if args.root is not None else (args.repo_id or DEFAULT_ROOT)
        try:
            episodes = load_lerobot_tracks(where, args.feature)
        except (FileNotFoundError, KeyError) as err:
            raise SystemExit(f"cannot read {args.feature!r} from {where}: {err}") from err
        tracks = [t.to(torch.float32) for t in episodes.tracks]
        source = {
            "root": str(where),
            "repo_id": args.repo_id or ("local/pusht_sfm" if args.root is None else None),
            "feature": args.feature,
            "names": episodes.names,
            "fps": episodes.fps,
        }
        channels_default = None
    if not tracks:
        raise SystemExit("the dataset holds no episodes")
    index = parse_channels(
        args.channels if args.channels is not None else channels_default, tracks[0].shape[0]
    )
    source["channels"] = index
    names = source.get("names")
    if isinstance(names, list) and len(names) == tracks[0].shape[0]:
        source["names"] = [names[i] for i in index]
    return [t[index].contiguous() for t in tracks], source


def episode_split(num: int, seed: int) -> list[torch.Tensor]:
    """8:1:1 by episode; with few episodes, validation and test still get one each (train the rest).

    ``split_tracks`` rounds 8:1:1 of 4 episodes to 3/1/0: no test set. Taking one episode from the
    training split for each empty held-out split keeps the protocol by-episode on small recordings.
    """
    if num < 3:
        raise SystemExit(f"{num} episode(s): a split by episode into train/validation/test needs at least 3")
    train, val, test = split_tracks(num, (0.8, 0.1, 0.1), seed)
    if len(val) == 0:
        train, val = train[:-1], train[-1:]
    if len(test) == 0:
        train, test = train[:-1], train[-1:]
    return [train, val, test]


def windows_of(tracks: list[torch.Tensor], episodes: torch.Tensor, length: int) -> torch.Tensor:
    """Non-overlapping ``length``-step windows ``(W, C, length)`` of the given episodes."""
    chosen = [tracks[i] for i in episodes.tolist()]
    if not any(t.shape[-1] >= length for t in chosen):
        return torch.zeros(0, tracks[0].shape[0], length)
    return make_windows(chosen, length, stride=length)[0]


# ------------------------------------------------------------------------------ methods


def make_forecaster(method: str, channels: int, args) -> Forecaster:
    overrides = model_sizes(args, SMOKE_MODEL if args.smoke else MODEL)
    overrides["max_atom_len"] = min(overrides["max_atom_len"], args.obs + args.pred)
    if method == "dense":
        return Forecaster(
            channels, args.obs, args.pred, frame=args.frame, method="dense", **dense_overrides(overrides)
        )
    return Forecaster(channels, args.obs, args.pred, frame=args.frame, **overrides)


def dense_overrides(overrides: dict) -> dict:
    """The sizes the dense config shares with sfm's (it has no atoms): the same network width and depth."""
    names = {f.name for f in fields(DenseFlowConfig)}
    return {k: v for k, v in overrides.items() if k in names}


def predict(forecaster: Forecaster, observed: torch.Tensor, samples: int, chunk: int, **kw) -> torch.Tensor:
    """``(B, samples, C, T_pred)`` in chunks of windows (bounded memory on large test sets)."""
    return torch.cat(
        [forecaster.predict(observed[i : i + chunk], samples, **kw) for i in range(0, len(observed), chunk)]
    )


def scores(point: torch.Tensor, samples: torch.Tensor, future: torch.Tensor) -> dict:
    """ADE/FDE of ``point`` ``(B, C, T)`` and best-of-K of ``samples`` ``(B, K, C, T)``, means over windows."""
    a, f = float(ade(point, future).mean()), float(fde(point, future).mean())
    ma, mf = float(min_ade(samples, future).mean()), float(min_fde(samples, future).mean())
    return {
        "ade": a,
        "fde": f,
        "fde_ade": fde_ade_ratio(f, a),
        "min_ade": ma,
        "min_fde": mf,
        "min_fde_ade": fde_ade_ratio(mf, ma),
    }


def table(rows: list[dict], samples: int, units: str) -> str:
    lines = [
        f"| method | ADE ({units}) | FDE ({units}) | FDE/ADE | minADE_{samples} | minFDE_{samples} "
        "| minFDE/minADE | guidance | train time (x sfm) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    base = next((r["train_s"] for r in rows if r["method"] == "sfm"), None)
    for r in rows:
        ratio = (
            "-"
            if r.get("train_s") is None
            else (f"{r['train_s'] / base:.2f}x" if base else f"{r['train_s']:.0f} s")
        )
        guidance = "-" if r.get("guidance") is None else f"{r['guidance']:g}"
        lines.append(
            f"| {r['method']} | {r['ade']:.4g} | {r['fde']:.4g} | {r['fde_ade']:.2f} | {r['min_ade']:.4g} "
            f"| {r['min_fde']:.4g} | {r['min_fde_ade']:.2f} | {guidance} | {ratio} |"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, help=f"local LeRobotDataset folder (default: {DEFAULT_ROOT})")
    parser.add_argument("--repo-id", help="the dataset's repo id; without --root, fetched from the Hub")
    parser.add_argument(
        "--feature", default="observation.state", help="numeric feature (observation.state, action...)"
    )
    parser.add_argument(
        "--rlds", type=Path, help="read an RLDS (TFDS) dataset folder instead of a LeRobotDataset"
    )
    parser.add_argument("--rlds-feature", default="steps/observation/state", help="per-step RLDS feature")
    parser.add_argument("--rlds-splits", nargs="+", help="RLDS splits to pool (default: every split found)")
    parser.add_argument("--channels", help="coordinates to keep, '0:3' or '0,1,2' (default: all; RLDS: 0:3)")
    parser.add_argument("--units", help="name of the feature's unit in the table (pixels, deg, m...)")
    parser.add_argument("--obs", type=int, default=8, help="observed steps per window")
    parser.add_argument("--pred", type=int, default=12, help="predicted steps per window")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    add_model_args(parser, batch_size=64)
    parser.add_argument("--frame", choices=["position", "displacement"], default="displacement")
    parser.add_argument("--samples", type=int, default=20, help="K of best-of-K")
    parser.add_argument(
        "--guidance", type=float, nargs="+", help="guidance scales tried on validation (1 1.5)"
    )
    add_run_args(
        parser,
        outputs="results.json, results.md, forecasts.png",
        saved="forecasts.npz",
        smoke="tiny models, 3 steps: checks the pipeline only",
        seed="episode split and training seed",
    )
    args = parser.parse_args(argv)
    package_versions()  # the code and packages this run starts with (read once)
    torch.set_num_threads(args.threads)
    args.steps = args.steps or (3 if args.smoke else 2000)
    args.guidance = args.guidance or ([1.0] if args.smoke else [1.0, 1.5])
    if args.obs < 2 or args.pred < 1:
        raise SystemExit("--obs must be >= 2 (constant velocity needs two points) and --pred >= 1")
    progress = not (args.no_progress or args.smoke)

    tracks, source = load_tracks(args)
    length = args.obs + args.pred
    longest = max(t.shape[-1] for t in tracks)
    if longest < length:
        raise SystemExit(
            f"the longest episode has {longest} steps, fewer than a window of {args.obs} + {args.pred}: "
            "lower --obs/--pred"
        )
    splits = episode_split(len(tracks), args.seed)
    train, val, test = (windows_of(tracks, s, length) for s in splits)
    if len(train) == 0 or len(test) == 0:
        raise SystemExit(
            f"{len(train)} training and {len(test)} test windows of {length} steps: episodes too short for "
            "this split; lower --obs/--pred or use another --seed"
        )
    channels = train.shape[1]
    print(
        f"{len(tracks)} episodes -> {len(train)}/{len(val)}/{len(test)} train/val/test windows of "
        f"{args.obs}+{args.pred} steps, {channels} coordinates",
        flush=True,
    )
    observed, future = test[..., : args.obs], test[..., args.obs :]
    chunk = 256

    rows, forecasts, models = [], {}, {}
    for method in args.methods:
        if method == "constant velocity":
            cv = constant_velocity(observed, args.pred)
            rows.append(
                {"method": method, **scores(cv, cv[:, None], future), "train_s": None, "guidance": None}
            )
            forecasts[method] = cv[:, None]
            continue
        torch.manual_seed(args.seed)  # Forecaster draws its initial weights from the global generator
        forecaster = make_forecaster(method, channels, args)
        start = time.perf_counter()
        forecaster.fit(train, args.steps, args.batch_size, args.lr, args.seed, progress)
        train_s = time.perf_counter() - start
        models[method] = forecaster.config.to_dict()

        def best_of(windows: torch.Tensor, guidance: float, fc: Forecaster = forecaster) -> torch.Tensor:
            torch.manual_seed(args.seed + 7)
            return predict(fc, windows[..., : args.obs], args.samples, chunk, guidance=guidance)

        guidance = args.guidance[0]
        if len(val) and len(args.guidance) > 1:  # chosen on validation only
            guidance = min(
                args.guidance, key=lambda g: float(min_ade(best_of(val, g), val[..., args.obs :]).mean())
            )
        point = predict(forecaster, observed, 1, chunk, deterministic=True, guidance=guidance)[:, 0]
        samples = best_of(test, guidance)
        rows.append(
            {"method": method, **scores(point, samples, future), "train_s": train_s, "guidance": guidance}
        )
        forecasts[f"{method} ({args.samples} samples)"] = samples
        print(f"[{method}] {json.dumps({k: v for k, v in rows[-1].items() if k != 'method'})}", flush=True)

    for r in rows:
        bad = [k for k in ("ade", "fde", "min_ade", "min_fde") if not math.isfinite(r[k])]
        if bad:
            raise SystemExit(f"{r['method']}: non-finite {bad}")
    units = args.units
    if units is None:  # the units of the datasets this benchmark names; others say so with --units
        default_pusht = args.rlds is None and args.root is None and args.repo_id is None
        units = (
            "m"
            if args.rlds is not None and args.channels is None
            else "px"
            if default_pusht
            else "feature units"
        )
    md = table(rows, args.samples, units)
    protocol = {
        "benchmark": "B4",
        "packages": package_versions(),
        "smoke": args.smoke,
        "source": source,
        "obs": args.obs,
        "pred": args.pred,
        "stride": length,
        "split": "8:1:1 by episode (val and test at least one episode each)",
        "seed": args.seed,
        "episodes": {k: s.tolist() for k, s in zip(("train", "val", "test"), splits, strict=True)},
        "windows": {"train": len(train), "val": len(val), "test": len(test)},
        "steps": args.steps,
        "batch_size": args.batch_size,
        "frame": args.frame,
        "models": models,
        "samples": args.samples,
        "guidance_grid": args.guidance,
        "best_of_k": "min over samples taken separately for ADE and FDE (LED/MoFlow)",
        "deterministic": "ADE/FDE of one sample integrated from Z_0 = 0",
        "threads": args.threads,
    }
    result = {"protocol": protocol, "results": rows, "table": md}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(result, indent=2))
    (args.out / "results.md").write_text(md + "\n")
    title = f"{source['feature']}: {args.obs} observed, {args.pred} predicted (test windows, {units})"
    pick = torch.linspace(0, len(test) - 1, min(6, len(test))).long()
    names = source.get("names") if isinstance(source.get("names"), list) else None
    viz.plot_forecasts(
        observed[pick],
        future[pick],
        {m: p[pick] for m, p in forecasts.items()},
        args.out / "forecasts.png",
        title=title,
        names=names,
    )
    if args.save_forecasts:
        info = {"title": title, "benchmark": "B4", "names": names, "units": units}
        viz.save_forecasts(args.out / "forecasts.npz", observed, future, forecasts, info)
    print(md)
    if args.smoke:
        print("(smoke run: tiny models, 3 steps; these numbers say nothing about the methods)")
    return result


if __name__ == "__main__":
    main()
