"""Benchmark B2: ETH/UCY forecasting, best-of-20 minADE / minFDE in metres, sfm against its baselines.

    python scripts/bench_eth_ucy.py --out runs/b2                          # all 5 scenes, 3000 steps each
    python scripts/bench_eth_ucy.py --out runs/b2 --scenes eth hotel --steps 5000
    python scripts/bench_eth_ucy.py --out /tmp/b2 --smoke                  # seconds: tiny model, 4 windows

Protocol (``../shared/docs/BENCHMARKS.md`` B2): per scene, train on ``<root>/<scene>/train`` (the
leave-one-scene-out split), pick the guidance scale on ``val`` (best-of-K minADE on at most
``--val-windows`` windows; never on test), report on every window of ``test``: 20 contiguous frames of
one pedestrian, 8 observed + 12 predicted, stride 1 (the version BENCHMARKS.md gives for LED and MoFlow,
test windows ETH 364, HOTEL 1197, UNIV 24334, ZARA1 2356, ZARA2 5910; ``--social-gan`` gives
Social-GAN's version, the one MoFlow's released code scores its student on: docs/benchmarks.md). The min
over the samples is taken separately for ADE and FDE. Methods, in the same run on the same windows:
constant velocity (deterministic), nearest futures (no model: the k-means of the futures that
followed the nearest training prefixes, ``NearestFutures``, its neighbours and pace floor picked on
``val``), sfm (``Forecaster(method="sfm")``) and the dense flow-matching ablation
(``Forecaster(method="dense")``, the same flow network on coordinates, no primitives); sfm and
dense share the network sizes, frame, steps and seed. Writes ``results.json`` and ``results.md``
under ``--out`` and prints the table, and keeps every fitted model in ``<out>/models`` (re-scored,
not retrained, by a ``--reuse`` run that changes only the sampling: ``--guidance``, ``--temperature``,
``--samples``, ``--pool``). ``--pool N`` draws N samples per window and scores ``--samples``
representatives of them (k-means medoids; ``--keep means``: the k-means centres, a quantiser of the
draws; ``--keep distinct``: the first distinct draws, sampling without replacement; no ground truth
is read). ``--tune-steps N`` then trains each fitted sampler
N steps on its own best of ``--samples`` draws of the training windows (``Forecaster.tune_best_of``,
the variety loss / IMLE objective; a fitted model saved by a run without it is tuned, not fitted
again; ``--tune-nearest``: towards the nearest futures of each prefix too). ``--from-nearest T``
starts each of sfm's and dense's sampled paths at flow time T from one of the nearest futures'
forecasts instead of from noise alone (SDEdit's rule; no retraining). Evaluation runs in chunks of
``--eval-batch`` windows (UNIV).

The helpers below are shared with ``bench_3d.py`` and ``bench_ablations.py`` (same folder).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path

import torch
from bench_args import package_versions
from torch import Tensor
from tqdm.auto import tqdm

from lerobot_sfm.augment import SYMMETRIES, with_symmetries
from lerobot_sfm.forecast import (
    KEEP,
    KMEANS_INITS,
    PACE_FLOOR,
    TUNE_PULLS,
    Forecaster,
    NearestFutures,
    constant_velocity,
)
from lerobot_sfm.frames import pace
from lerobot_sfm.metrics import distinct_samples, endpoint_spread, fde_ade_ratio, min_ade, min_fde
from lerobot_sfm.placement import SEQUENCE_GRADIENTS
from lerobot_sfm.train import loss_rise

REPO = Path(__file__).resolve().parents[1]

METHODS = ("constant velocity", "nearest futures", "sfm", "dense")
SMOKE_WINDOWS = 4  # test and validation windows per scene under --smoke


# --------------------------------------------------------------------------------------------- CLI
def add_common_args(p: argparse.ArgumentParser, default_steps: int = 3000) -> None:
    """Options every forecasting benchmark shares (B2, B3, B6): training, sizes, sampling, output."""
    p.add_argument("--out", type=Path, required=True, help="folder for results.json and results.md")
    p.add_argument("--smoke", action="store_true", help="tiny model, few steps, a few windows (seconds)")
    p.add_argument(
        "--steps", type=int, default=None, help=f"training steps per model (default {default_steps})"
    )
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument(
        "--retries",
        type=int,
        default=0,
        help="where a model's training diverges (lerobot_sfm.train.diverged), train it again from the same "
        "start at half the learning rate, up to this many times (Forecaster.fit(retries=...))",
    )
    p.add_argument(
        "--snapshot-every",
        type=int,
        default=0,
        help="also save the fitting model every this many steps, beside the row's model "
        "(<out>/models/<row>.step<N>.pt, e.g. eth__sfm.step300.pt; rescore_eth_ucy.py scores them; 0: off)",
    )
    p.add_argument("--samples", type=int, default=20, help="K of best-of-K")
    p.add_argument(
        "--tune-steps",
        type=int,
        default=0,
        help="after the fit, train sfm's and dense's samplers this many steps on their own best of "
        "--samples draws (Forecaster.tune_best_of; 0: off)",
    )
    p.add_argument("--tune-lr", type=float, default=2e-4, help="learning rate of --tune-steps")
    p.add_argument(
        "--tune-sample-steps",
        type=int,
        default=2,
        help="Euler steps of the tuned sampler (it then samples with them at evaluation too)",
    )
    p.add_argument(
        "--tune-sequence-gradient",
        choices=SEQUENCE_GRADIENTS,
        default=None,
        help="with --flow-space sequence: how the sampled chain passes the tuning's gradient "
        "(SFMModelConfig.sequence_gradient; default its 'slots')",
    )
    p.add_argument("--tune-batch-size", type=int, default=32, help="windows per step of --tune-steps")
    p.add_argument(
        "--tune-nearest",
        action="store_true",
        help="--tune-steps pulls a window's draws towards its own future and the 'nearest futures' "
        "forecasts of its prefix (their setting picked on val), not towards its own future alone "
        "(Forecaster.tune_best_of(targets=...))",
    )
    p.add_argument(
        "--tune-per-pace",
        action="store_true",
        help="with --pace: --tune-steps measures each window's misses in its walker's own pace, not metres",
    )
    p.add_argument(
        "--tune-fixed-noise",
        action="store_true",
        help="--tune-steps starts every window's --samples draws from the same fixed source draws, in "
        "tuning and at evaluation (Forecaster.tune_best_of(fixed_noise=True))",
    )
    p.add_argument(
        "--tune-pull",
        choices=TUNE_PULLS,
        default="gradient",
        help="how --tune-steps pulls each window's nearest draw to its future: 'gradient' through the "
        "sampler's steps, 'coupling' by flow matching from the winning source draw to the truth, no "
        "gradient through the samples, so a tiling placement flow tunes too (Forecaster.tune_best_of(pull=...))",
    )
    p.add_argument("--frame", default="displacement", choices=("displacement", "position"))
    p.add_argument("--dim", type=int, default=None, help="flow transformer width (sfm and dense)")
    p.add_argument("--depth", type=int, default=None, help="flow transformer blocks (sfm and dense)")
    p.add_argument("--sample-steps", type=int, default=None, help="ODE steps at sampling")
    p.add_argument(
        "--time-shift",
        type=float,
        default=None,
        help="move the flow's training times and sampling steps towards the noise (>1) or the data (<1), "
        "sfm and dense (lerobot_sfm.flow.shift_time; default 1: uniform)",
    )
    p.add_argument("--num-atoms", type=int, default=None, help="M, sfm dictionary size")
    p.add_argument("--max-atom-len", type=int, default=None, help="K, sfm longest atom")
    p.add_argument("--sparse", type=float, default=1.0, help="sfm event budget weight lambda_s")
    p.add_argument(
        "--time-tokens", action="store_true", help="sfm's flow gets one token per time step too (time_tokens)"
    )
    p.add_argument(
        "--residual", action="store_true", help="sfm adds its learned correction to the synthesis (residual)"
    )
    p.add_argument(
        "--placement",
        default="encoder",
        choices=("encoder", "tiling"),
        help="how sfm's dictionary side infers placements (SFMModelConfig.placement)",
    )
    p.add_argument(
        "--flow-space",
        default="placement",
        choices=("placement", "sequence"),
        help="what sfm's flow generates: the placement matrix, or (with --placement tiling) the chain as its "
        "atom ids (SFMModelConfig.flow_space)",
    )
    p.add_argument(
        "--onset-draw",
        default="bernoulli",
        choices=("bernoulli", "categorical"),
        help="how sfm's placement encoder draws events in training (SFMModelConfig.onset_draw)",
    )
    p.add_argument(
        "--rotate",
        action="store_true",
        help="sfm and dense train on windows turned by random angles in the x-y plane (augmentation)",
    )
    p.add_argument(
        "--heading",
        action="store_true",
        help="sfm and dense see every window turned to its observed heading (Forecaster(heading=True)), "
        "their forecasts turned back",
    )
    p.add_argument(
        "--pace",
        type=float,
        nargs="?",
        const=PACE_FLOOR,
        default=None,
        metavar="FLOOR",
        help="sfm and dense see every window's motion divided by its observed pace over the training "
        f"windows' mean pace, at least FLOOR (default {PACE_FLOOR}; Forecaster(pace=True, pace_floor=FLOOR)), "
        "their forecasts multiplied back",
    )
    p.add_argument(
        "--speed-range",
        type=float,
        nargs=2,
        default=None,
        metavar=("LOW", "HIGH"),
        help="sfm and dense train on windows whose motion is scaled by a factor drawn log-uniformly from "
        "[LOW, HIGH] (augmentation: the same paths walked faster or slower); default: none",
    )
    p.add_argument(
        "--guidance", type=float, nargs="+", default=[1.0, 1.5], help="guidance scales, one picked on val"
    )
    p.add_argument(
        "--temperature",
        type=float,
        nargs="+",
        default=[1.0],
        help="source-noise std scales (sample_temperature), picked on val together with the guidance",
    )
    p.add_argument(
        "--pool",
        type=int,
        default=None,
        help="draw this many samples per window and score --samples of them, chosen by --keep (no ground "
        "truth read); default: none",
    )
    p.add_argument(
        "--keep",
        default="representatives",
        choices=sorted(KEEP),
        help="which --samples of the --pool to score: k-means medoids (representatives), k-means centres "
        "(means: lerobot_sfm.forecast.cluster_means), or the first distinct draws (distinct: sampling "
        "without replacement)",
    )
    p.add_argument(
        "--nearest-neighbours",
        type=int,
        nargs="+",
        default=[100, 200, 400, 800],
        help="'nearest futures': how many nearest training prefixes' futures to cluster, one picked on val",
    )
    p.add_argument(
        "--nearest-pace-floor",
        type=float,
        nargs="+",
        default=[0.2, 0.4, 0.6],
        help="'nearest futures': the slowest pace (data units a step) a window is divided by, one picked on "
        "val together with --nearest-neighbours (lerobot_sfm.forecast.NearestFutures)",
    )
    p.add_argument(
        "--nearest-init",
        choices=KMEANS_INITS,
        default="farthest",
        help="'nearest futures' (and --from-nearest's lookup): k-means of the neighbours' futures starts "
        "from farthest-point seeds, or from the futures of the --samples nearest prefixes",
    )
    p.add_argument(
        "--nearest-first-step-weight",
        type=float,
        nargs="+",
        default=[1.0],
        help="'nearest futures': the weight of the first observed step's point in the prefix distance "
        "(rising linearly to 1 at the last; 1: every step alike), one picked on val with the others",
    )
    p.add_argument(
        "--nearest-frame-steps",
        type=int,
        nargs="+",
        help="'nearest futures': the walker frame's heading and pace are those of the prefix's last S "
        "observed points (default: the whole prefix), one picked on val with the others",
    )
    p.add_argument("--val-windows", type=int, default=256, help="validation windows for picking guidance")
    p.add_argument("--eval-batch", type=int, default=256, help="windows per sampling chunk")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: comparable, shared machines)")
    p.add_argument(
        "--reuse",
        action="store_true",
        help="keep rows already in <out>/rows made with the same settings (resume; split scenes over "
        "processes); where only the sampling options differ, re-score the model saved in <out>/models",
    )
    p.set_defaults(default_steps=default_steps)


def settings(args: argparse.Namespace) -> dict:
    """Training and model sizes from the preset (full or smoke) and the command-line overrides.

    ``net`` holds what sfm and dense share (so the gap between them is the primitives), ``sfm``
    what only the dictionary side has.
    """
    if args.smoke:
        net = dict(dim=16, depth=1, heads=2, context_hidden=32, sample_steps=2)
        sfm = dict(num_atoms=8, max_atom_len=4, encoder_hidden=16)
        steps = 3
    else:
        net = dict(dim=64, depth=2, heads=4, context_hidden=256, sample_steps=10)
        sfm = dict(num_atoms=64, max_atom_len=8)
        steps = args.default_steps
    for key in ("dim", "depth", "sample_steps"):
        if getattr(args, key) is not None:
            net[key] = getattr(args, key)
    if args.time_shift not in (None, 1.0):  # only when asked: rows saved before it existed stay reusable
        net["time_shift"] = args.time_shift
    for key in ("num_atoms", "max_atom_len"):
        if getattr(args, key) is not None:
            sfm[key] = getattr(args, key)
    sfm["energy"] = {"sparse": args.sparse}
    for flag in ("time_tokens", "residual"):  # only when asked: rows saved before these existed stay reusable
        if getattr(args, flag):
            sfm[flag] = True
    if args.placement != "encoder":
        sfm["placement"] = args.placement
    if args.onset_draw != "bernoulli":
        sfm["onset_draw"] = args.onset_draw
    if args.flow_space != "placement":
        sfm["flow_space"] = args.flow_space
    steps = args.steps if args.steps is not None else steps
    batch = min(args.batch_size, 16) if args.smoke else args.batch_size
    cfg = {"steps": steps, "batch_size": batch, "lr": args.lr, "frame": args.frame, "net": net, "sfm": sfm}
    if args.rotate:  # only when asked, as above
        cfg["rotate"] = True
    if args.speed_range is not None:  # as above
        cfg["speed_range"] = list(args.speed_range)
    if args.heading:  # as above
        cfg["heading"] = True
    if args.pace is not None:  # as above; the floor only where it is not the default
        cfg["pace"] = True
        if args.pace != PACE_FLOOR:
            cfg["pace_floor"] = args.pace
    if args.retries:  # as above
        cfg["retries"] = args.retries
    if getattr(args, "neighbours", 0):  # as above; only B2 has other agents to read
        cfg["neighbours"] = args.neighbours
    if getattr(args, "symmetries", None):  # as above; B2 only
        cfg["symmetries"] = sorted(set(args.symmetries))
    if args.tune_steps:  # as above
        cfg["tune"] = {
            "steps": 2 if args.smoke else args.tune_steps,
            "lr": args.tune_lr,
            "k": args.samples,
            "sample_steps": args.tune_sample_steps,
            "batch_size": min(args.tune_batch_size, 4) if args.smoke else args.tune_batch_size,
        }
        if args.tune_per_pace:  # only when asked: models tuned before the option existed stay reusable
            cfg["tune"]["per_pace"] = True
        if args.tune_fixed_noise:  # as above
            cfg["tune"]["fixed_noise"] = True
        if args.tune_sequence_gradient:  # as above
            cfg["tune"]["sequence_gradient"] = args.tune_sequence_gradient
        if args.tune_pull != "gradient":  # as above
            cfg["tune"]["pull"] = args.tune_pull
        if args.tune_nearest:  # as above; the teacher's grid is part of what the tuned model depends on
            cfg["tune"]["nearest"] = lookup_settings(args)
    return cfg


def lookup_settings(args: argparse.Namespace) -> dict:
    """The grid of the ``nearest futures`` lookup (its row, ``--from-nearest``'s starts, ``--tune-nearest``'s
    teacher): ``--nearest-neighbours`` and ``--nearest-pace-floor``, and ``--nearest-init``,
    ``--nearest-first-step-weight`` and ``--nearest-frame-steps`` only where they are not the defaults,
    so that rows and models saved before those options existed stay reusable."""
    grid = {"neighbours": args.nearest_neighbours, "pace_floor": args.nearest_pace_floor}
    if args.nearest_init != "farthest":
        grid["init"] = args.nearest_init
    if args.nearest_first_step_weight != [1.0]:
        grid["first_step_weight"] = args.nearest_first_step_weight
    if args.nearest_frame_steps:
        grid["frame_steps"] = args.nearest_frame_steps
    return grid


# --------------------------------------------------------------------------------------------- data
def subsample(windows: Tensor, limit: int | None, *alongside: Tensor | None) -> Tensor | tuple:
    """At most ``limit`` windows, evenly spread over the set (deterministic, keeps every scene part);
    with ``alongside`` tensors (one row per window, or None), those rows too, as a tuple."""
    keep = slice(None)
    if limit is not None and len(windows) > limit:
        keep = torch.linspace(0, len(windows) - 1, limit).round().long()
    if not alongside:
        return windows[keep]
    return windows[keep], *(None if a is None else a[keep] for a in alongside)


def split_windows(
    scene: str, split: str, root: Path, social_gan: bool = False, neighbours: int = 0
) -> tuple[Tensor, Tensor | None]:
    """One split's windows of ``scene`` (every ``OBS + PRED`` contiguous frames of one pedestrian,
    stride 1; ``social_gan``: Social-GAN's version) and, with ``neighbours`` K > 0, the observed
    prefixes of the K agents nearest each window's walker (``neighbour_prefixes``; None for K = 0)."""
    from lerobot_sfm.data.eth_ucy import (
        FRAME_STEP,
        OBS,
        PRED,
        neighbour_prefixes,
        read_eth_ucy,
        tracks_to_windows,
    )

    tracks = read_eth_ucy(scene, split, root)
    windows = tracks_to_windows(tracks, OBS + PRED, 1, FRAME_STEP, social_gan=social_gan)[0]
    if not neighbours:
        return windows, None
    return windows, neighbour_prefixes(
        tracks, OBS + PRED, OBS, neighbours, 1, FRAME_STEP, social_gan=social_gan
    )


def mean_step(windows: Tensor) -> float:
    """Mean distance between consecutive frames over every window: the walkers' speed per frame."""
    return float(pace(windows).mean())  # every window has the same length: the mean of their paces


# --------------------------------------------------------------------------------------------- methods
def build(
    method: str, channels: int, obs: int, pred: int, cfg: dict, frame: str | None = None, **overrides
) -> Forecaster:
    """A Forecaster of ``method`` with the shared sizes; ``overrides`` replace config fields (ablations)."""
    kwargs = dict(cfg["net"])
    if method == "sfm":
        kwargs.update(cfg["sfm"])
        if "energy" in overrides:
            overrides = {**overrides, "energy": {**cfg["sfm"]["energy"], **overrides["energy"]}}
    kwargs.update(overrides)
    frames = {flag: cfg.get(flag, False) for flag in ("heading", "pace")}
    frames["pace_floor"] = cfg.get("pace_floor", PACE_FLOOR)
    frames["neighbours"] = cfg.get("neighbours", 0)
    return Forecaster(channels, obs, pred, frame=frame or cfg["frame"], method=method, **frames, **kwargs)


def best_of(
    forecaster: Forecaster | None,
    windows: Tensor,
    obs: int,
    samples: int,
    chunk: int,
    seed: int,
    guidance: float = 1.0,
    progress: bool = False,
    desc: str = "eval",
    temperature: float = 1.0,
    pool: int | None = None,
    keep: str = "representatives",
    neighbours: Tensor | None = None,
    init_from: NearestFutures | None = None,
    init_time: float = 0.0,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-window minADE, minFDE, distinct forecasts (:func:`distinct_samples`) and the forecasts'
    spread at the horizon (:func:`endpoint_spread`, metres) ``(W,)`` of ``samples``;
    ``None`` is constant velocity; a :class:`NearestFutures` forecasts with nothing to sample.
    ``neighbours``: the agents around each window, for a forecaster that reads them. ``init_from``:
    each sample's path starts from one of these nearest futures' forecasts at ``init_time``
    (``Forecaster.predict(init=...)``).

    Sampling runs ``chunk`` windows at a time so that UNIV's 24334 windows x 20 samples fit; the
    seed is set once, so the numbers depend on (seed, chunk), not on anything run before.
    """
    observed, future = windows[..., :obs], windows[..., obs:]
    if forecaster is None:
        cv = constant_velocity(observed, future.shape[-1])[:, None]
        one = torch.ones(len(cv), dtype=torch.long)
        return min_ade(cv, future), min_fde(cv, future), one, endpoint_spread(cv)
    torch.manual_seed(seed)
    ades, fdes, distinct, spread = [], [], [], []
    for i in tqdm(range(0, len(windows), chunk), desc=desc, disable=not progress, dynamic_ncols=True):
        if isinstance(forecaster, NearestFutures):
            s = forecaster.predict(observed[i : i + chunk], samples)
        else:
            init = None if init_from is None else init_from.predict(observed[i : i + chunk], samples)
            s = forecaster.predict(
                observed[i : i + chunk],
                samples,
                guidance=guidance,
                temperature=temperature,
                pool=pool,
                keep=keep,
                neighbours=None if neighbours is None else neighbours[i : i + chunk],
                init=init,
                init_time=init_time,
            )
        ades.append(min_ade(s, future[i : i + chunk]))
        fdes.append(min_fde(s, future[i : i + chunk]))
        distinct.append(distinct_samples(s))
        spread.append(endpoint_spread(s))
    return torch.cat(ades), torch.cat(fdes), torch.cat(distinct), torch.cat(spread)


def run_method(
    method: str,
    train: Tensor,
    val: Tensor,
    test: Tensor,
    obs: int,
    args: argparse.Namespace,
    cfg: dict,
    label: str | None = None,
    frame: str | None = None,
    group: str = "",
    neighbours: dict[str, Tensor] | None = None,
    **overrides,
) -> dict:
    """Fit (unless constant velocity), pick guidance on ``val``, evaluate best-of-K on ``test``.

    ``neighbours`` ``{"train": ..., "val": ..., "test": ...}``: the agents around each split's
    windows (:func:`lerobot_sfm.data.eth_ucy.neighbour_prefixes`), where ``cfg["neighbours"]`` asks
    for them.

    Every row is also written to ``<out>/rows/<group>__<label>.json`` with the settings that made it;
    under ``--reuse`` a row whose file holds the same settings (and window counts) is read back
    instead of recomputed, so a killed run resumes and scenes can be split over processes.
    """
    label = label or method
    made_by = row_settings(args, cfg, method, frame, overrides, train, val, test)
    stem = f"{group}__{label}".replace("/", "_").replace(" ", "_")
    path = args.out / "rows" / f"{stem}.json"
    if args.reuse and path.exists():
        saved = json.loads(path.read_text())
        saved["settings"] = method_settings(saved["settings"])  # rows saved with the whole cfg compare too
        if saved["settings"] == made_by:
            print(f"[{group}] {label}: reused {path}", flush=True)
            return saved["row"]
        if trained_on(training_settings(saved["settings"])) != trained_on(training_settings(made_by)):
            changed = sorted(
                k
                for k in made_by.keys() | saved["settings"].keys()
                if made_by.get(k) != saved["settings"].get(k)
            )
            raise SystemExit(
                f"{path} was made with other settings ({', '.join(changed)} differ): run without "
                "--reuse to recompute it, or write to another --out"
            )
        # only the sampling differs: evaluate again, from the saved model where there is one
    model_path = args.out / "models" / f"{stem}.pt"
    row = evaluate_method(
        method,
        train,
        val,
        test,
        obs,
        args,
        cfg,
        label,
        frame,
        saved_model=(model_path, training_settings(made_by)),
        neighbours=neighbours,
        **overrides,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"settings": made_by, "row": row}, indent=2) + "\n")
    return row


def row_settings(
    args: argparse.Namespace, cfg: dict, method: str, frame, overrides: dict, *splits: Tensor
) -> dict:
    """What a row depends on (JSON-shaped, so a saved row compares equal to a fresh one)."""
    made_by = {
        "method": method,
        "frame": frame or cfg["frame"],
        "overrides": overrides,
        "cfg": cfg,
        "windows": [len(s) for s in splits],
        "data_sum": [round(float(s.double().sum()), 6) for s in splits],  # same windows, not just as many
        **{
            k: getattr(args, k, None)
            for k in ("smoke", "samples", "guidance", "val_windows", "seed", "eval_batch")
        },
    }
    if args.temperature != [1.0]:  # only when asked: rows saved before the option existed stay reusable
        made_by["temperature"] = args.temperature
    if args.pool is not None:  # as above
        made_by["pool"] = args.pool
    if args.keep != "representatives":  # as above
        made_by["keep"] = args.keep
    if args.keep == "means":  # cluster_means starts from the first distinct draws, where rows saved
        made_by["means_start"] = "distinct"  # before started from the first draws: those score again
    if method == "nearest futures":
        made_by["nearest"] = lookup_settings(args)
    if getattr(args, "from_nearest", None) and method in ("sfm", "dense"):  # B2 only; as above
        made_by["from_nearest"] = {"init_time": args.from_nearest, **lookup_settings(args)}
    return method_settings(json.loads(json.dumps(made_by)))


SAMPLING_SETTINGS = (
    "samples",
    "guidance",
    "val_windows",
    "eval_batch",
    "temperature",
    "pool",
    "keep",
    "means_start",
    "nearest",
    "from_nearest",
)


def training_settings(made_by: dict) -> dict:
    """What the trained model depends on: ``made_by`` without the sampling and scoring options."""
    return {k: v for k, v in made_by.items() if k not in SAMPLING_SETTINGS}


def trained_on(training: dict) -> dict:
    """``training`` settings as the model's weights read them: the fit and the best-of-K tuning read
    the training windows alone, so the validation and test windows' counts and sums are left out (a
    run that picks its settings on other ``--val-windows`` re-scores the saved model instead of
    fitting it again), except where the tuning's teacher is picked on ``val`` (``tune.nearest``)."""
    if (training["cfg"].get("tune") or {}).get("nearest"):
        return training
    return {**training, "windows": training["windows"][:1], "data_sum": training["data_sum"][:1]}


def fit_settings(training: dict) -> dict:
    """``training`` settings without the best-of-K tuning: what the model it starts from depends on."""
    return {**training, "cfg": {k: v for k, v in training["cfg"].items() if k != "tune"}}


def method_settings(made_by: dict) -> dict:
    """``made_by`` without the settings its method does not read: only sfm reads ``cfg["sfm"]``
    (so a dense or constant-velocity row is reused by a run that changes only sfm's options)."""
    if made_by["method"] == "sfm" or "sfm" not in made_by["cfg"]:
        return made_by
    return {**made_by, "cfg": {k: v for k, v in made_by["cfg"].items() if k != "sfm"}}


def evaluate_method(
    method: str,
    train: Tensor,
    val: Tensor,
    test: Tensor,
    obs: int,
    args: argparse.Namespace,
    cfg: dict,
    label: str,
    frame: str | None = None,
    saved_model: tuple[Path, dict] | None = None,
    neighbours: dict[str, Tensor] | None = None,
    **overrides,
) -> dict:
    """One row, computed: fit, pick guidance (and temperature) on ``val``, best-of-K on ``test``.

    Constant velocity fits nothing. ``saved_model`` is ``(path, training settings)``: the fitted
    model is saved there with its settings, and under ``--reuse`` a model saved with the same
    settings is loaded instead of trained again (so other sampling options cost no training).
    """
    progress = not args.no_progress
    around = neighbours or {}
    row: dict = {"method": label, "test_windows": len(test)}
    if method == "constant velocity":
        start = time.perf_counter()
        a, f, n, spread = best_of(None, test, obs, 1, args.eval_batch, args.seed)
        row.update(train_s=0.0, eval_s=time.perf_counter() - start, guidance=None, samples=1)
    elif method == "nearest futures":
        row.update(nearest_futures(train, val, test, obs, args, progress, label))
        a, f, n, spread = row.pop("scores")
    else:
        forecaster, fitted = fitted_forecaster(
            method, train, val, obs, args, cfg, frame, saved_model, around, overrides
        )
        row.update(fitted)
        temperatures = list(dict.fromkeys(args.temperature))
        init_times = list(dict.fromkeys(getattr(args, "from_nearest", None) or [0.0]))
        init_from = None
        if init_times != [0.0]:  # the lookup the paths start from, its setting picked on val as its row's
            init_from = pick_nearest(train, val, obs, args, lookup_settings(args))[0]
            row["from_nearest"] = lookup_picked(init_from)
        grid = [(g, t, i) for i in init_times for t in temperatures for g in dict.fromkeys(args.guidance)]

        def name(g: float, t: float, i: float) -> str | float:  # guidance alone while the rest stay off
            if init_from is not None:
                return f"guidance {g}, temperature {t}, from the nearest futures at t={i}"
            return g if temperatures == [1.0] else f"guidance {g}, temperature {t}"

        if len(grid) > 1 and len(val):
            score = {
                name(g, t, i): float(
                    best_of(
                        forecaster,
                        val,
                        obs,
                        args.samples,
                        args.eval_batch,
                        args.seed + 7,
                        g,
                        temperature=t,
                        pool=args.pool,
                        keep=args.keep,
                        neighbours=around.get("val"),
                        init_from=init_from,
                        init_time=i,
                    )[0].mean()
                )
                for g, t, i in grid
            }
            guidance, temperature, init_time = min(grid, key=lambda gti: score[name(*gti)])
            row["val_min_ade"] = score
        else:
            guidance, temperature, init_time = grid[0]
        start = time.perf_counter()
        a, f, n, spread = best_of(
            forecaster,
            test,
            obs,
            args.samples,
            args.eval_batch,
            args.seed + 7,
            guidance,
            progress,
            label,
            temperature=temperature,
            pool=args.pool,
            keep=args.keep,
            neighbours=around.get("test"),
            init_from=init_from,
            init_time=init_time,
        )
        if init_from is not None:
            row["init_time"] = init_time
        row.update(
            eval_s=time.perf_counter() - start,
            guidance=guidance,
            temperature=temperature,
            samples=args.samples,
            pool=args.pool,
            keep=args.keep if args.pool is not None else None,
        )
    row.update(
        ade=float(a.mean()),
        fde=float(f.mean()),
        distinct=float(n.double().mean()),
        spread_m=float(spread.mean()),  # how far the K forecasts fan out at the horizon
    )
    if method == "sfm":  # how well the dictionary side says the test windows (it reads their future)
        a, f = forecaster.composition_errors(test)
        row.update(composition_ade=float(a.mean()), composition_fde=float(f.mean()))
    row["fde_ade"] = fde_ade_ratio(row["fde"], row["ade"])
    return row


def pick_nearest(
    train: Tensor, val: Tensor, obs: int, args: argparse.Namespace, grid: dict
) -> tuple[NearestFutures, dict[str, float]]:
    """:class:`NearestFutures` on ``train`` with the setting of ``grid`` (:func:`lookup_settings`:
    ``{"neighbours": [...], "pace_floor": [...]}``, and ``"init"``, ``"first_step_weight"`` and
    ``"frame_steps"`` where they are not the defaults) of the best best-of-K minADE on ``val``, and
    every setting's score."""
    init = grid.get("init", "farthest")
    axes = {  # the grid's axes, each setting a dict of NearestFutures' arguments
        "pace_floor": grid["pace_floor"],
        "neighbours": grid["neighbours"],
        "first_step_weight": grid.get("first_step_weight", [1.0]),
        "frame_steps": grid.get("frame_steps", [None]),  # None: the whole prefix
    }
    settings = [
        dict(zip(axes, v, strict=True)) for v in itertools.product(*(dict.fromkeys(a) for a in axes.values()))
    ]

    def made(setting: dict) -> NearestFutures:
        return NearestFutures(obs, train.shape[-1] - obs, chunk=args.eval_batch, init=init, **setting).fit(
            train
        )

    def name(setting: dict) -> str:  # the two later axes named only where the grid has them
        words = f"neighbours {setting['neighbours']}, pace floor {setting['pace_floor']}"
        for key in ("first_step_weight", "frame_steps"):
            if key in grid:
                words += f", {key.replace('_', ' ')} {setting[key]}"
        return words

    score = {}
    if len(settings) > 1 and len(val):
        for setting in settings:
            score[name(setting)] = float(
                best_of(made(setting), val, obs, args.samples, args.eval_batch, 0)[0].mean()
            )
    return made(min(settings, key=lambda setting: score.get(name(setting), 0.0))), score


def lookup_picked(nearest: NearestFutures) -> dict:
    """The setting a :func:`pick_nearest` lookup was made with, as its row records it."""
    return {
        "neighbours": nearest.neighbours,
        "pace_floor": nearest.pace_floor,
        "first_step_weight": nearest.first_step_weight,
        "frame_steps": nearest.frame_steps,
    }


def lookup_of_row(row_file: Path, train: Tensor, obs: int) -> NearestFutures:
    """The ``nearest futures`` lookup as the saved row ``<out>/rows/<scene>__nearest_futures.json``
    picked it (its neighbours, pace floor, step weights, frame and k-means start), fitted to
    ``train`` (the scene's training windows) with the images the row's run added, so that pictures and
    compositions draw the lookup a table row scored. Errors say where the file is another method's or
    was made on other training windows (another scene or ``--root``)."""
    if not row_file.is_file():
        raise SystemExit(
            f"no row at {row_file}: pass <out>/rows/<scene>__nearest_futures.json of a bench run"
        )
    saved = json.loads(row_file.read_text())
    settings, row = saved["settings"], saved["row"]
    if settings["method"] != "nearest futures":
        raise SystemExit(f"{row_file} is a row of {settings['method']}: pass a nearest futures row")
    train = with_symmetries(train, settings["cfg"].get("symmetries") or [])
    if round(float(train.double().sum()), 6) != settings["data_sum"][0]:
        raise SystemExit(
            f"{row_file} was made on other training windows: pass the row of this scene and --root"
        )
    nearest = NearestFutures(
        obs,
        train.shape[-1] - obs,
        row["neighbours"],
        row["pace_floor"],
        init=settings.get("nearest", {}).get("init", "farthest"),
        first_step_weight=row.get("first_step_weight", 1.0),  # rows saved before the options existed
        frame_steps=row.get("frame_steps"),
    )
    return nearest.fit(train)


def nearest_futures(
    train: Tensor, val: Tensor, test: Tensor, obs: int, args: argparse.Namespace, progress: bool, label: str
) -> dict:
    """The ``nearest futures`` row's settings, picked on ``val`` from ``--nearest-neighbours`` x
    ``--nearest-pace-floor`` by best-of-K minADE, and its per-window scores on ``test`` (``scores``)."""
    nearest, score = pick_nearest(train, val, obs, args, lookup_settings(args))
    start = time.perf_counter()
    scores = best_of(nearest, test, obs, args.samples, args.eval_batch, 0, progress=progress, desc=label)
    return {
        "train_s": 0.0,
        "eval_s": time.perf_counter() - start,
        **lookup_picked(nearest),
        "val_min_ade": score,
        "guidance": None,
        "samples": args.samples,
        "scores": scores,
    }


def fitted_forecaster(
    method: str,
    train: Tensor,
    val: Tensor,
    obs: int,
    args: argparse.Namespace,
    cfg: dict,
    frame: str | None,
    saved_model: tuple[Path, dict] | None,
    around: dict[str, Tensor],
    overrides: dict,
) -> tuple[Forecaster, dict]:
    """The row's model and its training record: fitted (or, under ``--reuse``, loaded from
    ``saved_model``), then, where ``cfg["tune"]`` asks, its sampler tuned on its best of K draws.

    The fitted model is saved at ``saved_model[0]`` with the settings that do not include the
    tuning, the tuned one beside it (``<stem>.tuned.pt``) with all of them, so a run that adds or
    changes the tuning starts from the fitted model instead of fitting it again. With
    ``cfg["tune"]["nearest"]`` the tuning's targets are each training window's own future and the
    ``nearest futures`` forecasts of its prefix (:func:`pick_nearest` on ``val``)."""
    progress = not args.no_progress
    tune = cfg.get("tune")
    tuned_model = None
    if saved_model is not None and tune:
        tuned_model = (saved_model[0].with_suffix(".tuned.pt"), saved_model[1])
        saved_model = (saved_model[0], fit_settings(saved_model[1]))
    if args.reuse and tuned_model is not None:
        forecaster, fitted = load_fitted(tuned_model)
        if forecaster is not None:
            print(f"[{method}] re-scoring the model saved in {tuned_model[0]}", flush=True)
            return forecaster, fitted
    forecaster, fitted = load_fitted(saved_model) if args.reuse else (None, {})
    if forecaster is None:
        channels, length = train.shape[1], train.shape[2]
        torch.manual_seed(args.seed)  # initial weights too: a row must not depend on the rows before it
        forecaster = build(method, channels, obs, length - obs, cfg, frame, **overrides)
        every = args.snapshot_every if saved_model is not None else 0

        def snapshot(step: int) -> None:  # the last step's weights are the row's model itself
            if every and (step + 1) % every == 0 and step + 1 < cfg["steps"]:
                path = saved_model[0].with_suffix(f".step{step + 1}.pt")
                forecaster.save(path, training=saved_model[1], snapshot_step=step + 1)

        start = time.perf_counter()
        history = forecaster.fit(
            train,
            cfg["steps"],
            cfg["batch_size"],
            cfg["lr"],
            args.seed,
            progress=progress,
            rotate=cfg.get("rotate", False),
            speed_range=cfg.get("speed_range"),
            retries=cfg.get("retries", 0),
            neighbours=around.get("train"),
            on_step=snapshot,
        )
        last, best, _ = loss_rise(history)
        fitted = {
            "train_s": time.perf_counter() - start,
            "first_loss": history[0]["loss"],
            "final_loss": history[-1]["loss"],
            # means over 100 steps: a last mean far above the best says the run diverged
            "last_loss_mean": last,
            "best_loss_mean": best,
            "trained_lr": max(step["lr"] for step in history),  # below --lr where a retry trained it
        }
        if saved_model is not None:
            forecaster.save(saved_model[0], training=saved_model[1], **fitted)
            save_history(history, saved_model[0])
    elif not tune:
        print(f"[{method}] re-scoring the model saved in {saved_model[0]}", flush=True)
    if not tune:
        return forecaster, fitted
    print(
        f"[{method}] tuning the sampler on its best of {tune['k']} draws, {tune['steps']} steps", flush=True
    )
    start = time.perf_counter()
    targets, teacher = None, {}
    if tune.get("nearest"):
        nearest, _ = pick_nearest(train, val, obs, args, tune["nearest"])

        def own_and_nearest_futures(w: Tensor) -> Tensor:
            # a training window's own prefix is among its neighbours, so the teacher sees its future too
            return torch.cat([w[:, None, :, obs:], nearest.predict(w[..., :obs], tune["k"])], 1)

        targets = own_and_nearest_futures
        teacher = {"tune_nearest": lookup_picked(nearest)}
        print(
            f"[{method}] tuning towards each prefix's nearest futures too ({teacher['tune_nearest']})",
            flush=True,
        )
    history = forecaster.tune_best_of(
        train,
        tune["steps"],
        tune["k"],
        tune["batch_size"],
        tune["lr"],
        tune["sample_steps"],
        args.seed,
        progress=progress,
        rotate=cfg.get("rotate", False),
        neighbours=around.get("train"),
        per_pace=tune.get("per_pace", False),
        fixed_noise=tune.get("fixed_noise", False),
        sequence_gradient=tune.get("sequence_gradient"),
        targets=targets,
        pull=tune.get("pull", "gradient"),
    )
    window = min(100, len(history))
    fitted = {
        **fitted,
        "tune_s": time.perf_counter() - start,
        # the best-of-K miss (min ADE + min FDE, metres; the gradient pull's loss) over the first and the
        # last steps: what the tuning gained in training
        "tune_first_loss_mean": sum(r["min_ade"] + r["min_fde"] for r in history[:window]) / window,
        "tune_last_loss_mean": sum(r["min_ade"] + r["min_fde"] for r in history[-window:]) / window,
        **teacher,
    }
    if tuned_model is not None:
        forecaster.save(tuned_model[0], training=tuned_model[1], **fitted)
        save_history(history, tuned_model[0])
    return forecaster, fitted


def save_history(history: list[dict[str, float]], model_path: Path) -> None:
    """The training's per-step losses beside its model (``<stem>.history.json``) and their curves
    (``<stem>.losses.png``, running means over 100 steps), to see whether and where a run diverged."""
    from lerobot_sfm import viz

    model_path.with_suffix(".history.json").write_text(json.dumps(history) + "\n")
    keys = ("loss", "psi_rec", "psi_flow", "flow", "residual", "endpoint", "min_ade", "min_fde")
    viz.plot_losses(history, model_path.with_suffix(".losses.png"), keys=keys, smooth=100)


def load_fitted(saved_model: tuple[Path, dict] | None) -> tuple[Forecaster | None, dict]:
    """The model saved at ``saved_model[0]`` and its training record, if its settings match; else None."""
    if saved_model is None or not saved_model[0].exists():
        return None, {}
    forecaster, extra = Forecaster.load(saved_model[0])
    if "training" not in extra or trained_on(extra["training"]) != trained_on(saved_model[1]):
        return None, {}
    kept = ("train_s", "first_loss", "final_loss", "last_loss_mean", "best_loss_mean", "trained_lr")
    kept += ("tune_s", "tune_first_loss_mean", "tune_last_loss_mean", "tune_nearest")
    return forecaster, {k: extra[k] for k in kept if k in extra}  # older files lack the means


# --------------------------------------------------------------------------------------------- output
def average(rows: list[dict], groups: list[str], key: str) -> dict[str, dict]:
    """Mean ADE / FDE over ``groups`` (scenes, scenarios) per method, the way papers average scenes."""
    out = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method and r[key] in groups]
        a = sum(r["ade"] for r in mine) / len(mine)
        f = sum(r["fde"] for r in mine) / len(mine)
        out[method] = {"ade": a, "fde": f, "fde_ade": fde_ade_ratio(f, a), "groups": len(mine)}
    return out


def scene_table(rows: list[dict], groups: list[str], key: str, avg: dict[str, dict]) -> str:
    """``| method | <group> ADE/FDE ... | average | FDE/ADE |``, the layout of the published tables."""
    head = ["method", *(f"{g} ADE/FDE" for g in groups), "average ADE/FDE", "FDE/ADE"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method, m in avg.items():
        cells = [method]
        for g in groups:
            (r,) = [r for r in rows if r["method"] == method and r[key] == g]
            cells.append(f"{r['ade']:.3f}/{r['fde']:.3f}")
        cells += [f"{m['ade']:.3f}/{m['fde']:.3f}", f"{m['fde_ade']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_outputs(out: Path, result: dict, table: str, title: str) -> None:
    """``results.json`` (everything) and ``results.md`` (the table), and print the table."""
    out.mkdir(parents=True, exist_ok=True)
    for r in result["results"]:
        if not all(math.isfinite(r[k]) for k in ("ade", "fde")):
            print(f"warning: non-finite error for {r}", file=sys.stderr)
    (out / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "results.md").write_text(table + "\n")
    print(f"\n{title}\n\n{table}", flush=True)


def protocol(args: argparse.Namespace, cfg: dict, **extra) -> dict:
    return {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "smoke": args.smoke,
        "samples": args.samples,
        "pool": args.pool,
        "best_of": "min over samples taken separately for ADE and FDE (LED / MoFlow)",
        "guidance_grid": args.guidance,
        "val_windows": args.val_windows,
        "seed": args.seed,
        "torch_threads": torch.get_num_threads(),
        "packages": package_versions(),
        **cfg,
        **extra,
    }


# --------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    from lerobot_sfm.data.eth_ucy import OBS, PRED, SCENES

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=REPO.parent / "shared" / "data" / "eth_ucy")
    p.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--social-gan", action="store_true", help="Social-GAN's windows (drop lone pedestrians)")
    p.add_argument(
        "--neighbours",
        type=int,
        default=0,
        help="sfm and dense also read the observed prefixes of the K agents nearest each window's walker "
        "(Forecaster(neighbours=K)); 0: none",
    )
    p.add_argument(
        "--from-nearest",
        type=float,
        nargs="+",
        default=None,
        metavar="T",
        help="sfm and dense start each sample's path at flow time T from one of the 'nearest futures' "
        "forecasts (Forecaster.predict(init=..., init_time=T); the lookup's setting picked on val from "
        "the --nearest-* grid); one T picked on val with the guidance and "
        "temperature; default: from noise",
    )
    p.add_argument(
        "--symmetries",
        nargs="+",
        choices=SYMMETRIES,
        default=[],
        help="train every method (the lookup's database too) on the training windows and their images: "
        "'mirror' reflects each path (y -> -y), 'reverse' plays it backwards "
        "(lerobot_sfm.augment.with_symmetries); default: the windows as they are",
    )
    add_common_args(p)
    args = p.parse_args(argv)
    if args.from_nearest is not None:
        if not all(0 < t < 1 for t in args.from_nearest):
            p.error(f"--from-nearest times must be in (0, 1) (0: from noise alone), got {args.from_nearest}")
        if args.pool is not None:
            p.error("--from-nearest gives each of the --samples paths its own start: it does not take --pool")
    if not all(0 < w <= 1 for w in args.nearest_first_step_weight):
        p.error(f"--nearest-first-step-weight must be in (0, 1], got {args.nearest_first_step_weight}")
    if not all(2 <= s <= OBS for s in args.nearest_frame_steps or [OBS]):
        p.error(
            f"--nearest-frame-steps must be in 2..{OBS} (the observed steps), got {args.nearest_frame_steps}"
        )
    if args.symmetries and args.neighbours:
        p.error(
            "--symmetries has no images of the other agents (a reversed window's would be their futures): drop --neighbours"
        )
    package_versions()  # the code and packages this run starts with (read once)
    torch.set_num_threads(args.threads)
    cfg = settings(args)
    limit = SMOKE_WINDOWS if args.smoke else None

    rows = []
    for scene in args.scenes:
        splits, around = {}, {}
        for split in ("train", "val", "test"):
            splits[split], around[split] = split_windows(
                scene, split, args.root, args.social_gan, args.neighbours
            )
        train = with_symmetries(splits["train"], args.symmetries)
        test, around["test"] = subsample(splits["test"], limit, around.get("test"))
        val_limit = min(limit, args.val_windows) if limit else args.val_windows
        val, around["val"] = subsample(splits["val"], val_limit, around.get("val"))
        speed = {"train": mean_step(train), "test": mean_step(test)}
        images = f" ({len(train)} with their images)" if args.symmetries else ""
        print(
            f"[{scene}] train {len(splits['train'])}{images}, val {len(val)} (for guidance), test {len(test)} windows; "
            f"mean step {speed['train']:.3f} m (train), {speed['test']:.3f} m (test)",
            flush=True,
        )
        for method in args.methods:
            row = run_method(
                method, train, val, test, OBS, args, cfg, label=method, group=scene, neighbours=around
            )
            row.update(scene=scene, train_windows=len(splits["train"]), mean_step_m=speed)
            if args.symmetries:
                row["train_windows_with_images"] = len(train)
            rows.append(row)
            print(f"[{scene}] {method}: minADE {row['ade']:.3f} m, minFDE {row['fde']:.3f} m", flush=True)

    avg = average(rows, args.scenes, "scene")
    table = scene_table(rows, args.scenes, "scene", avg)
    windows = (
        "Social-GAN (min_ped=1)" if args.social_gan else "every contiguous window (BENCHMARKS.md's counts)"
    )
    result = {
        "benchmark": "B2 ETH/UCY",
        "protocol": protocol(
            args, cfg, root=str(args.root), scenes=args.scenes, windows=windows, obs=OBS, pred=PRED
        ),
        "results": rows,
        "average": avg,
    }
    title = f"ETH/UCY, best-of-{args.samples} minADE/minFDE (m), windows: {windows}"
    write_outputs(args.out, result, table, title)
    return 0


if __name__ == "__main__":
    sys.exit(main())
