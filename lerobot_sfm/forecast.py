"""Trajectory forecasting with the joint model: observed prefix in, future paths out.

The timeline covers the observed prefix and the future (``L = T_obs + T_pred``) in the chosen
frame, anchored at the last observed point; the context ``h`` is the observed prefix in that
frame. Errors are reported on the future part, in physical units.

``method="dense"`` swaps the joint model for :class:`lerobot_sfm.dense.DenseFlowModel` (the same
flow network on coordinates, no primitives) behind the same frames, context and prefix anchoring,
so the benchmarks compare the two on equal terms.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import asdict, fields
from pathlib import Path

import torch
from torch import Tensor

from .dense import DenseFlowConfig, DenseFlowModel
from .frames import check_frame, frame_scale, from_frame, heading_angle, pace, rotate_plane, to_frame
from .metrics import ade, fde, repeated_samples
from .model import SFMModel, SFMModelConfig, check_finite
from .placement import SEQUENCE_GRADIENTS
from .train import diverged, fit

METHODS = ("sfm", "dense")
TUNE_PULLS = ("gradient", "coupling")  # how tune_best_of pulls each window's nearest draw to its truth
# With ``pace``, a walker standing still would have its jitter blown up to a full walk; windows
# slower than this fraction of the training windows' mean pace are scaled as if at that fraction.
# (A walker who starts off from standing still is still blown up by up to 1 / floor.)
PACE_FLOOR = 0.2


def constant_velocity(observed: Tensor, pred_len: int) -> Tensor:
    """Deterministic baseline: continue the last observed step, ``(B, C, T_obs)`` to ``(B, C, T_pred)``."""
    velocity = observed[..., -1:] - observed[..., -2:-1]
    steps = torch.arange(1, pred_len + 1, dtype=observed.dtype, device=observed.device)
    return observed[..., -1:] + velocity * steps


KMEANS_INITS = ("farthest", "first")


def check_kmeans_init(init: str) -> None:
    if init not in KMEANS_INITS:
        raise ValueError(f"unknown init {init!r}: use one of {KMEANS_INITS}")


def kmeans(x: Tensor, k: int, iters: int = 10, init: str | Tensor = "farthest") -> tuple[Tensor, Tensor]:
    """k-means of each row's ``S`` points ``(B, S, D)`` (squared distance): the centres ``(B, k, D)`` and
    the seed points' indices ``(B, k)``.

    ``init="farthest"``: seeded by farthest-point sampling from the point nearest the row's mean, so
    it is deterministic, every seed is one of the points and the outliers are among them.
    ``init="first"``: the row's first ``k`` points, for i.i.d. draws a random start that is still a
    function of the draws. A ``(B, k)`` tensor: the indices of each row's seed points. At most
    ``iters`` Lloyd steps, fewer where every row's centres stop moving (a fixed point stays one, so
    stopping there changes nothing); a cluster that loses every member keeps its centre.
    """
    b = x.shape[0]
    rows = torch.arange(b, device=x.device)

    def sq_dist(centres: Tensor) -> Tensor:  # (B, S, k'), without the (B, S, k', D) differences in memory
        return torch.cdist(x, centres, compute_mode="donot_use_mm_for_euclid_dist").pow(2)

    if isinstance(init, Tensor):
        if init.shape != (b, k):
            raise ValueError(f"seed indices must be (B, k) = {(b, k)}, got {tuple(init.shape)}")
        seeds = init
    elif init == "first":
        seeds = torch.arange(k, device=x.device).expand(b, k)
    else:
        check_kmeans_init(init)
        first = sq_dist(x.mean(1, keepdim=True))[..., 0].argmin(1)
        chosen, nearest = [first], sq_dist(x[rows, first][:, None])[..., 0]
        for _ in range(k - 1):
            far = nearest.argmax(1)
            chosen.append(far)
            nearest = torch.minimum(nearest, sq_dist(x[rows, far][:, None])[..., 0])
        seeds = torch.stack(chosen, 1)  # (B, k)
    centres = x[rows[:, None], seeds]
    for _ in range(iters):
        member = torch.nn.functional.one_hot(sq_dist(centres).argmin(-1), k).to(x.dtype)  # (B, S, k)
        count = member.sum(1)
        mean = member.transpose(1, 2) @ x / count.clamp(min=1)[..., None]
        moved = torch.where(count[..., None] > 0, mean, centres)
        if torch.equal(moved, centres):
            break
        centres = moved
    return centres, seeds


def check_kept(k: int, samples: int) -> None:
    """Raise ``ValueError`` unless ``k`` forecasts can be kept from ``samples`` draws."""
    if not 1 <= k <= samples:
        raise ValueError(f"k must be in 1..{samples} (the samples drawn per row), got {k}")


def representative_samples(paths: Tensor, k: int, iters: int = 10) -> Tensor:
    """``k`` of each row's samples that stand for all of them: ``(B, S, C, T)`` to ``(B, k, C, T)``.

    :func:`kmeans` over each row's ``S`` samples (flattened), then each cluster's member nearest its
    centre. Every kept path is one of the samples (for sfm still a composition of atoms); no ground
    truth is read, so best-of-``k`` over them is an honest forecast set that spreads its ``k``
    guesses over the distribution instead of spending several on one mode.
    """
    b, s = paths.shape[:2]
    check_kept(k, s)
    if k == s:
        return paths
    x = paths.flatten(2)
    rows = torch.arange(b, device=x.device)
    centres, seeds = kmeans(x, k, iters)
    dist = (x[:, :, None] - centres[:, None]).pow(2).sum(-1)
    member = torch.nn.functional.one_hot(dist.argmin(-1), k).bool()
    pick = torch.where(member, dist, torch.inf).argmin(1)  # (B, k): each cluster's member nearest its centre
    empty = ~member.any(1)
    pick = torch.where(empty, seeds, pick)  # a cluster that lost every member: its seed sample
    return paths[rows[:, None], pick]


def cluster_means(paths: Tensor, k: int, iters: int = 50) -> Tensor:
    """``k`` forecasts that quantise each row's samples: ``(B, S, C, T)`` to the centres ``(B, k, C, T)``
    of :func:`kmeans` over the flattened paths, started from the first ``k`` distinct draws.

    Best-of-``k`` scores a set by its member nearest the truth, so what serves a forecast
    distribution best is a ``k``-point quantiser of it (for squared error, k-means' centres), not
    ``k`` independent draws, which spend several guesses on one mode and leave the others thin. The
    start is the first ``k`` distinct draws (:func:`distinct_first`; for i.i.d. draws a random
    start): two equal seeds would give two centres that stay equal at every step, one forecast
    spent twice, and a discrete generator (sfm's compositions) does draw one path several times.
    The farthest-point seeds of :func:`representative_samples` keep outliers as clusters of their
    own. A centre is the mean of its cluster's draws, so for sfm it is not itself a composition of
    atoms (:func:`representative_samples` keeps one draw a cluster). No ground truth is read.
    """
    check_kept(k, paths.shape[1])
    if k == paths.shape[1]:
        return paths
    centres, _ = kmeans(paths.flatten(2), k, iters, init=distinct_first(paths)[:, :k])
    return centres.view(paths.shape[0], k, *paths.shape[2:])


def distinct_first(paths: Tensor) -> Tensor:
    """The order ``(B, S)`` of each row's samples ``(B, S, C, T)`` that puts those repeating no earlier
    sample (:func:`~lerobot_sfm.metrics.repeated_samples`) first, then the repeats, each in draw order."""
    return repeated_samples(paths).to(torch.uint8).argsort(dim=1, stable=True)


def first_distinct(paths: Tensor, k: int) -> Tensor:
    """``k`` of each row's samples ``(B, S, C, T)``: those that repeat no earlier sample, in draw order,
    then (where fewer than ``k`` are distinct) the repeats, in draw order.

    Keeping the first ``k`` distinct draws is sampling ``k`` forecasts without replacement from the
    generator's own distribution: a discrete generator (sfm's compositions) can draw one forecast
    several times, and best-of-``k`` gains nothing from a guess it already has.
    """
    check_kept(k, paths.shape[1])
    order = distinct_first(paths)[:, :k]
    return paths[torch.arange(len(paths), device=paths.device)[:, None], order]


KEEP = {"representatives": representative_samples, "means": cluster_means, "distinct": first_distinct}


class NearestFutures:
    """Best-of-K with no model: the futures of the training windows whose observed prefixes are
    nearest, summarised by k-means into K paths.

    Every window is put in its walker's frame: relative to its last observed point, turned so that
    the prefix's overall motion points along the first axis (:func:`~lerobot_sfm.frames.heading_angle`,
    the plane of the first two coordinates) and divided by its pace (the prefix's mean step,
    :func:`~lerobot_sfm.frames.pace`), or by ``pace_floor`` (physical units) where the pace is below
    it, so that a walker standing still does not have its jitter blown up to a walk; with
    ``frame_steps`` S, heading and pace are those of the prefix's last S points only, so that a walker
    who has just turned or slowed is framed by how they move now. A prefix's ``neighbours`` nearest
    training prefixes in that frame give their futures: Euclidean, each observed step's point
    weighted from ``first_step_weight`` (the first) rising linearly to 1 (the last), so that a
    match on the latest steps counts more than one on where the walker was seconds ago; and
    :func:`kmeans` of those futures gives the K forecasts, turned and scaled back into the prefix's
    own frame. ``init="farthest"`` starts k-means from farthest-point seeds (outlying futures among
    them), ``"first"`` from the futures of the K nearest prefixes (the neighbours come nearest
    first), so that the clusters form around the most similar walkers' futures. Nothing is learned
    and no future of the forecast window is read; the forecasts are deterministic. What it measures:
    how far the demonstrated futures of similar prefixes, kept as they are, already go under
    best-of-K (B2, ``docs/benchmarks.md``; the neighbours and pace floor default to the setting B2's
    validation windows pick most often, on pedestrians in metres at 2.5 frames a second; the step
    weights and frame to every step alike and the whole prefix, since the 0.1 and last 5 points
    that B2's validation picks forecast two of its five test scenes worse).
    """

    def __init__(
        self,
        obs_len: int,
        pred_len: int,
        neighbours: int = 400,
        pace_floor: float = 0.4,
        iters: int = 20,
        chunk: int = 256,
        init: str = "farthest",
        first_step_weight: float = 1.0,
        frame_steps: int | None = None,
    ) -> None:
        check_kmeans_init(init)
        if obs_len < 2 or pred_len < 1:
            raise ValueError(f"need obs_len >= 2 and pred_len >= 1, got {obs_len} and {pred_len}")
        if neighbours < 1 or pace_floor <= 0 or iters < 0 or chunk < 1:
            raise ValueError(
                "need neighbours >= 1, pace_floor > 0, iters >= 0 and chunk >= 1, got "
                f"{neighbours}, {pace_floor}, {iters} and {chunk}"
            )
        frame_steps = obs_len if frame_steps is None else frame_steps
        if not 0 < first_step_weight <= 1 or not 2 <= frame_steps <= obs_len:
            raise ValueError(
                f"need 0 < first_step_weight <= 1 and frame_steps in 2..{obs_len} (the observed steps), "
                f"got {first_step_weight} and {frame_steps}"
            )
        self.obs_len, self.pred_len = obs_len, pred_len
        self.neighbours, self.pace_floor, self.iters, self.chunk = neighbours, pace_floor, iters, chunk
        self.init, self.first_step_weight, self.frame_steps = init, first_step_weight, frame_steps
        self.key_weights = torch.linspace(first_step_weight, 1.0, obs_len)  # (T_obs,), on each step's point
        self.prefixes: Tensor | None = None  # (N, C * obs_len), walker frame, as search keys
        self.futures: Tensor | None = None  # (N, C * pred_len), walker frame

    def walker_frame(self, observed: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The anchor ``(B, C, 1)``, turn ``(B,)`` and scale ``(B,)`` that take windows with these
        prefixes ``(B, C, T_obs)`` to their walkers' frames: ``rotate_plane(x - anchor, -turn) / scale``."""
        recent = observed[..., -self.frame_steps :]
        return observed[..., -1:], heading_angle(recent), pace(recent).clamp(min=self.pace_floor)

    def keys(self, prefixes: Tensor) -> Tensor:
        """The search keys ``(B, C * T_obs)`` of prefixes ``(B, C, T_obs)`` already in their walkers' frames."""
        return (prefixes * self.key_weights.to(prefixes)).flatten(1)

    def _check(self, x: Tensor, steps: int, what: str) -> None:
        if x.dim() != 3 or x.shape[1] < 2 or x.shape[2] != steps:
            raise ValueError(f"{what} must be (N, C >= 2, {steps}), got {tuple(x.shape)}")
        check_finite(what, x)

    def fit(self, windows: Tensor) -> NearestFutures:
        """Keep the training windows ``(N, C, T_obs + T_pred)`` in their walkers' frames."""
        self._check(windows, self.obs_len + self.pred_len, "training windows")
        anchor, turn, scale = self.walker_frame(windows[..., : self.obs_len])
        y = rotate_plane(windows - anchor, -turn) / scale[:, None, None]
        self.prefixes = self.keys(y[..., : self.obs_len])
        self.futures = y[..., self.obs_len :].flatten(1)
        return self

    @torch.no_grad()
    def predict(self, observed: Tensor, num_samples: int = 20) -> Tensor:
        """``num_samples`` forecasts ``(B, num_samples, C, T_pred)`` of prefixes ``(B, C, T_obs)``."""
        if self.prefixes is None or self.futures is None:
            raise ValueError("NearestFutures is not fitted: call fit(training windows) first")
        self._check(observed, self.obs_len, "observed")
        channels = observed.shape[1]
        if channels * self.obs_len != self.prefixes.shape[1]:
            raise ValueError(f"observed has {channels} coordinates, the training windows had another number")
        neighbours = min(self.neighbours, len(self.prefixes))
        if not 1 <= num_samples <= neighbours:
            raise ValueError(
                f"num_samples must be in 1..{neighbours} (the neighbours whose futures are clustered), "
                f"got {num_samples}"
            )
        anchor, turn, scale = self.walker_frame(observed)
        keys = self.keys(rotate_plane(observed - anchor, -turn) / scale[:, None, None])
        out = []
        for i in range(0, len(keys), self.chunk):  # a chunk's distances to every training prefix at once
            near = (
                torch.cdist(keys[i : i + self.chunk], self.prefixes).topk(neighbours, largest=False).indices
            )
            out.append(kmeans(self.futures[near], num_samples, self.iters, self.init)[0])
        centres = torch.cat(out).view(len(keys) * num_samples, channels, self.pred_len)
        turn, scale = turn.repeat_interleave(num_samples), scale.repeat_interleave(num_samples)
        paths = rotate_plane(centres * scale[:, None, None], turn)
        return paths.view(len(keys), num_samples, channels, self.pred_len) + anchor[:, None]


class Forecaster:
    """A joint model fitted to forecast ``pred_len`` steps from ``obs_len`` observed ones.

    Args:
        channels: coordinates per step.
        obs_len, pred_len: the split of every window.
        frame: ``"position"`` or ``"displacement"``.
        scale: physical units per model unit (default: measured on the training windows).
        method: ``"sfm"`` (:class:`SFMModel`) or ``"dense"`` (:class:`DenseFlowModel`, the ablation
            without primitives).
        heading: turn every window about its anchor so that its observed prefix heads along the first
            axis (:func:`lerobot_sfm.frames.heading_angle`), and every forecast back. The model then
            sees motion relative to the walker's own heading: a dictionary spends no atoms on the
            same turn in every direction, and a scene's walking directions carry over to another's.
            Measured on B2 (``docs/benchmarks.md``): sfm's atoms then say the windows far better,
            but its forecasts are no better than with ``fit(rotate=True)``; with ``pace`` and the
            sequence flow, closer on ZARA1 and ZARA2 and further on ETH (the five-scene average
            0.305/0.501 to 0.313/0.530 m), while dense's average improves (0.298/0.525 to
            0.289/0.508); off by default, since sfm's average is worse.
        pace: divide every window's motion about its anchor by its observed prefix's pace (mean step
            length, :func:`lerobot_sfm.frames.pace`, over the training windows' mean pace, at least
            ``pace_floor``), and multiply every forecast back. The model then sees motion in
            units of the walker's own speed: one atom serves a slow and a fast walker, and a test
            scene whose walkers are faster than any training scene's (B2's ETH) is not out of range.
            Measured on B2: sfm's ETH and HOTEL forecasts improve (-23 % and -11 % minADE) and its
            ZARA1 ones get worse (ZARA2's too, but only through a training that diverged: with
            ``fit(retries=1)`` the B2 average improves, 0.360/0.635 to 0.341/0.587 m). Off by
            default: it pays where the test walkers' speeds differ from the training walkers'.
        pace_floor: the least factor ``pace`` divides by (default :data:`PACE_FLOOR`); 1 scales
            only the windows faster than the training mean, and leaves the slower ones as they are.
        neighbours: how many other agents' observed prefixes the context also holds (0: none).
            Every window then comes with ``(K, C, T_obs)`` positions of the agents around it over
            its observed steps, nearest first, NaN where an agent is absent
            (:func:`lerobot_sfm.data.eth_ucy.neighbour_prefixes`). They enter the context relative
            to the window's anchor, in its frame (turned and paced with it), with a flag per step
            saying who is there: the social context that published ETH/UCY forecasters read.
            Measured on B2 with 4 (``docs/benchmarks.md``): dense's average is unchanged (0.299/0.526
            to 0.303/0.530 m), and its forecasts read how crowded a scene is more than where the
            others go; hence off.
        model: overrides of :class:`SFMModelConfig` fields (``num_atoms``, ``max_atom_len``, ...),
            or of :class:`DenseFlowConfig` fields for ``method="dense"``.
    """

    def __init__(
        self,
        channels: int,
        obs_len: int,
        pred_len: int,
        frame: str = "displacement",
        scale: float | None = None,
        method: str = "sfm",
        heading: bool = False,
        pace: bool = False,
        pace_floor: float = PACE_FLOOR,
        neighbours: int = 0,
        **model: object,
    ) -> None:
        check_frame(frame)
        if heading and channels < 2:
            raise ValueError(f"heading turns the plane of the first two coordinates: needs 2, got {channels}")
        if not pace_floor > 0:
            raise ValueError(
                f"pace_floor must be > 0 (the least factor a window is divided by), got {pace_floor}"
            )
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}: use one of {METHODS}")
        if not isinstance(neighbours, int) or neighbours < 0:
            raise ValueError(
                f"neighbours must be an integer >= 0 (agents in the context), got {neighbours!r}"
            )
        if obs_len < 2:
            raise ValueError(
                f"obs_len must be >= 2 (constant velocity and the frames need two points), got {obs_len}"
            )
        self.obs_len, self.pred_len, self.frame, self.scale = obs_len, pred_len, frame, scale
        self.method, self.heading, self.pace, self.pace_floor = method, heading, pace, pace_floor
        self.pace_ref: float | None = None  # the training windows' mean pace, measured by fit()
        self.neighbours = neighbours
        self.neighbour_scale: float | None = None  # RMS distance to the neighbours, measured by fit()
        # (k, rows, L) unit source draws the sampler was tuned on (tune_best_of(fixed_noise=True))
        self.noise_bank: Tensor | None = None
        length = obs_len + pred_len
        cond_dim = channels * obs_len + neighbours * (channels + 1) * obs_len
        if method == "sfm":
            self.config = SFMModelConfig(channels=channels, length=length, cond_dim=cond_dim, **model)
            self.model = SFMModel(self.config)
        else:
            allowed = {f.name for f in fields(DenseFlowConfig)} - {"channels", "length", "cond_dim"}
            unknown = sorted(set(model) - allowed)
            if unknown:
                raise ValueError(
                    f"method='dense' has no primitives: {unknown} do not apply; it takes {sorted(allowed)}"
                )
            self.config = DenseFlowConfig(channels=channels, length=length, cond_dim=cond_dim, **model)
            self.model = DenseFlowModel(self.config)

    @property
    def anchor_index(self) -> int:
        return self.obs_len - 1

    @property
    def source_rows(self) -> int:
        """Rows of the flow's source noise per step: sfm's (:attr:`SFMModel.flow_rows`), dense's coordinates."""
        return self.model.flow_rows if self.method == "sfm" else self.config.channels

    def _check(self, x: Tensor, steps: int, what: str) -> None:
        if x.dim() != 3 or x.shape[1] != self.config.channels or x.shape[2] != steps:
            raise ValueError(
                f"{what} must be (N, {self.config.channels}, {steps}) = (windows, coordinates, steps), "
                f"got {tuple(x.shape)}"
            )
        check_finite(what, x)

    def canonical(self, observed: Tensor) -> tuple[Tensor | None, Tensor | None]:
        """The turn ``(B,)`` (``heading``) and the speed factor ``(B,)`` (``pace``) that take each window
        of the prefixes ``observed`` ``(B, C, T_obs)`` to the model's frame; ``None`` where off."""
        angle = heading_angle(observed) if self.heading else None
        if not self.pace:
            return angle, None
        if self.pace_ref is None:
            raise ValueError("the forecaster is not fitted: call fit() first (its reference pace is unknown)")
        return angle, (pace(observed) / self.pace_ref).clamp(min=self.pace_floor)

    def encode(self, windows: Tensor, neighbours: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Physical windows ``(N, C, L)`` (and their neighbours' prefixes ``(N, K, C, T_obs)``) to
        model-frame trajectories, validity and context."""
        y, valid = self.to_model(windows)
        around = self.neighbour_frame(neighbours, windows[..., : self.obs_len])
        return y, valid, self.context(y[..., : self.obs_len], around)

    def to_model(self, windows: Tensor) -> tuple[Tensor, Tensor]:
        """Physical windows ``(N, C, L)`` to model-frame trajectories and validity."""
        y, valid = to_frame(windows, self.anchor_index, self.frame, self.scale)
        angle, factor = self.canonical(windows[..., : self.obs_len])
        # both frames are linear in the motion about the anchor, so turning and scaling commute with them
        if angle is not None:
            y = rotate_plane(y, -angle)
        if factor is not None:
            y = y / factor[:, None, None]
        return y, valid

    def neighbour_frame(
        self, neighbours: Tensor | None, observed: Tensor, scaled: bool = True
    ) -> Tensor | None:
        """Neighbours' prefixes ``(N, K, C, T_obs)`` in the model frame of the windows whose prefixes
        are ``observed`` ``(N, C, T_obs)``: relative to each anchor, turned and paced with it, over
        :attr:`neighbour_scale` (unless not ``scaled``); ``neighbours`` slots, NaN where no agent
        is. ``None`` for a forecaster without neighbours."""
        if not self.neighbours:
            if neighbours is not None:
                raise ValueError(
                    "this forecaster reads no neighbours (made with neighbours=0): drop neighbours=, or "
                    "make and fit a Forecaster(neighbours=K) to use them"
                )
            return None
        n, c, t = observed.shape
        if neighbours is None:
            raise ValueError(
                f"this forecaster reads {self.neighbours} neighbours per window: pass neighbours=(N, K, "
                f"{c}, {t}) prefixes of the agents around each window (NaN where absent; "
                "lerobot_sfm.data.eth_ucy.neighbour_prefixes)"
            )
        if neighbours.dim() != 4 or neighbours.shape[0] != n or neighbours.shape[2:] != (c, t):
            raise ValueError(
                f"neighbours must be (N, K, C, T_obs) = ({n}, K, {c}, {t}), got {tuple(neighbours.shape)}"
            )
        if torch.isinf(neighbours).any():
            raise ValueError("neighbours hold inf: mark an absent agent with NaN, not inf")
        k = self.neighbours
        angle, factor = self.canonical(observed)
        rel = neighbours[:, :k] - observed[:, None, :, -1:]
        if rel.shape[1] < k:  # fewer given than the context holds: the rest are absent
            rel = torch.cat([rel, rel.new_full((n, k - rel.shape[1], c, t), float("nan"))], 1)
        if angle is not None:
            rel = rotate_plane(rel.flatten(0, 1), -angle.repeat_interleave(k)).view(n, k, c, t)
        if factor is not None:
            rel = rel / factor[:, None, None, None]
        if not scaled:
            return rel
        if self.neighbour_scale is None:
            raise ValueError(
                "the forecaster is not fitted: call fit() first (its neighbour scale is unknown)"
            )
        return rel / self.neighbour_scale

    def to_world(self, y: Tensor, observed: Tensor) -> Tensor:
        """Model-frame trajectories ``(B, S, C, L)`` of the prefixes ``observed`` ``(B, C, T_obs)`` back
        to physical coordinates (scaled and turned back first, with ``pace`` and ``heading``)."""
        angle, factor = self.canonical(observed)
        if factor is not None:
            y = y * factor[:, None, None, None]
        if angle is not None:
            angle = angle.repeat_interleave(y.shape[1])
            y = rotate_plane(y.flatten(0, 1), angle).reshape(y.shape)
        anchor = observed[..., -1][:, None].expand(-1, y.shape[1], -1)
        return from_frame(y, anchor, self.anchor_index, self.frame, self.scale)

    def context(self, observed_frame: Tensor, around: Tensor | None = None) -> Tensor:
        """``(B, cond_dim)`` context from the observed prefix in the model frame, then (with
        neighbours) their model-frame prefixes ``around`` (:meth:`neighbour_frame`, 0 where absent) and
        whether each is there at each step."""
        if self.frame == "displacement":
            observed_frame = observed_frame.clone()
            observed_frame[..., 0] = 0  # the first step has no predecessor
        if around is None:
            return observed_frame.flatten(1)
        present = ~around[:, :, 0].isnan()  # (B, K, T_obs)
        return torch.cat(
            [observed_frame.flatten(1), around.nan_to_num(0.0).flatten(1), present.flatten(1)], 1
        )

    def fit(
        self,
        windows: Tensor,
        steps: int = 1000,
        batch_size: int = 64,
        lr: float = 1e-3,
        seed: int = 0,
        progress: bool = True,
        rotate: bool = False,
        speed_range: tuple[float, float] | None = None,
        retries: int = 0,
        neighbours: Tensor | None = None,
        on_step: Callable[[int], None] | None = None,
    ) -> list[dict[str, float]]:
        """Fit the dictionary and the flow jointly on physical windows ``(N, C, T_obs + T_pred)``.

        ``method="dense"`` fits the flow alone (there is no dictionary to seed from segments).
        ``rotate`` turns every training window by a random angle in the plane of its first two
        coordinates (the ground plane of pedestrians or a flight): headings are arbitrary, so
        this multiplies the data without inventing motion. The dictionary is seeded unrotated.
        ``speed_range`` ``(low, high)`` scales every training window's motion about its anchor by a
        factor drawn log-uniformly from it: the same path walked faster or slower, for test scenes
        whose walkers are faster or slower than the training scenes' (B2 prints each split's mean
        step; measured there on ETH, ``docs/benchmarks.md``: no help to sfm). Both augmentations
        draw from their own streams, so the windows of every batch are those of a run without them.
        With ``pace`` the reference pace is measured here too, on the observed prefixes.
        ``retries``: where a run diverges (:func:`lerobot_sfm.train.diverged`; sfm's placement
        encoder can collapse into many poor events mid-run and not recover), train again from the
        same start at half the learning rate, up to that many times. A retry is the run a fresh
        forecaster would make at that rate, and the history returned is the last run's (its ``lr``
        says the rate). ``neighbours`` ``(N, K, C, T_obs)``: the agents around each window, for a
        forecaster made with ``neighbours > 0`` (the augmentations turn and scale them with it).
        ``on_step(step)`` runs after every training step (:func:`lerobot_sfm.train.fit`), with this
        forecaster holding that step's weights, so it can :meth:`save` snapshots of the run (a
        retry runs it again from step 0).
        """
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        start = {k: v.clone() for k, v in self.model.state_dict().items()} if retries else None
        self._check(windows, self.obs_len + self.pred_len, "training windows")
        if rotate and self.config.channels < 2:
            raise ValueError(f"rotate needs at least 2 coordinates (a plane), got {self.config.channels}")
        if rotate and self.heading:
            raise ValueError(
                "rotate turns windows by random angles, and heading turns every window to its own "
                "heading first, which undoes them: use one of the two"
            )
        if speed_range is not None and self.pace:
            raise ValueError(
                "speed_range scales windows' motion, and pace divides every window by its own pace, "
                "which undoes it: use one of the two"
            )
        if speed_range is not None and not 0 < speed_range[0] <= speed_range[1]:
            raise ValueError(
                f"speed_range must be (low, high) with 0 < low <= high, got {tuple(speed_range)}"
            )
        torch.manual_seed(seed)
        if self.scale is None:
            self.scale = frame_scale(windows, self.anchor_index, self.frame)
        observed = windows[..., : self.obs_len]
        if self.pace and self.pace_ref is None:
            self.pace_ref = float(pace(observed).mean().clamp(min=1e-8))
        around = self.neighbour_frame(neighbours, observed, scaled=False)
        if around is not None:
            if self.neighbour_scale is None:  # RMS distance to the neighbours present
                last = around[..., -1][~around[..., -1].isnan()]
                self.neighbour_scale = float(last.pow(2).mean().sqrt().clamp(min=1e-8)) if len(last) else 1.0
            around = around / self.neighbour_scale
        y, valid = self.to_model(windows)
        cond = self.context(y[..., : self.obs_len], around)
        if self.method == "sfm":
            self.model.dictionary.init_from_segments(y, valid, generator=torch.Generator().manual_seed(seed))
        gen = torch.Generator().manual_seed(seed + 1)
        turns = torch.Generator().manual_seed(seed + 2)  # its own stream: same batches as without rotate
        speeds = torch.Generator().manual_seed(seed + 3)  # likewise
        log_speeds = None if speed_range is None else [math.log(v) for v in speed_range]

        def loss_fn(step: int):
            idx = torch.randint(len(y), (batch_size,), generator=gen)
            if not rotate and log_speeds is None:
                return self.model.loss(y[idx], valid[idx], cond[idx])
            y_aug = y[idx]
            around_aug = None if around is None else around[idx]
            if rotate:
                turn = torch.rand(batch_size, generator=turns) * 2 * math.pi
                y_aug = rotate_plane(y_aug, turn)
                if around_aug is not None:
                    k = around_aug.shape[1]
                    turned = rotate_plane(around_aug.flatten(0, 1), turn.repeat_interleave(k))
                    around_aug = turned.view(around_aug.shape)
            if log_speeds is not None:  # both frames are linear in the motion about the anchor
                lo, hi = log_speeds
                factor = (lo + (hi - lo) * torch.rand(batch_size, generator=speeds)).exp()
                y_aug = y_aug * factor[:, None, None]
                if around_aug is not None:
                    around_aug = around_aug * factor[:, None, None, None]
            return self.model.loss(y_aug, valid[idx], self.context(y_aug[..., : self.obs_len], around_aug))

        history = fit(
            self.model,
            loss_fn,
            steps,
            lr=lr,
            progress=progress,
            desc=self.method,
            warn_diverged=not retries,
            on_step=on_step,
        )
        message = diverged(history) if retries else None
        if message is None:
            return history
        warnings.warn(
            f"{self.method}: {message}; training again from the same start at lr {lr / 2:g}",
            RuntimeWarning,
            stacklevel=2,
        )
        self.model.load_state_dict(start)
        return self.fit(
            windows,
            steps,
            batch_size,
            lr / 2,
            seed,
            progress,
            rotate,
            speed_range,
            retries - 1,
            neighbours,
            on_step,
        )

    @torch.no_grad()
    def predict(
        self,
        observed: Tensor,
        num_samples: int = 1,
        deterministic: bool = False,
        anchor_prefix: bool = True,
        pool: int | None = None,
        keep: str = "representatives",
        neighbours: Tensor | None = None,
        **sampling,
    ) -> Tensor:
        """Future paths ``(B, num_samples, C, T_pred)`` from observed prefixes ``(B, C, T_obs)``.

        ``deterministic`` integrates from ``Z_0 = 0``. ``anchor_prefix`` fixes the onsets of the
        observed part to the events the dictionary side finds there, so the flow only places the
        events of the future around them (the prefix anchors the placement). For
        ``method="dense"`` it fixes the observed coordinates themselves. ``pool`` draws that many
        samples per prefix and keeps ``num_samples`` of them: ``keep="representatives"`` k-means
        medoids (:func:`representative_samples`), ``"means"`` the k-means centres of the draws
        (:func:`cluster_means`), ``"distinct"`` the first distinct draws (:func:`first_distinct`).
        ``neighbours`` ``(B, K, C, T_obs)``: the agents around each prefix, for a forecaster made
        with ``neighbours > 0``. ``init`` ``(B, num_samples, C, T_pred)``
        with ``init_time`` in ``(0, 1)``: a guessed future per sample (for instance
        :class:`NearestFutures`' forecasts) that each sample's path starts from, at that time of the
        flow's path (SDEdit's rule); the flow refines it for this prefix, and a higher ``init_time``
        keeps more of it. For sfm the guess enters as the chain of atoms that says its whole window,
        which then stands in for ``anchor_prefix``'s chain of the prefix alone.
        """
        self._check(observed, self.obs_len, "observed prefix")
        if keep not in KEEP:
            raise ValueError(f"unknown keep {keep!r}: use one of {sorted(KEEP)}")
        if pool is not None:
            if pool < num_samples or deterministic:
                raise ValueError(
                    f"pool ({pool}) draws the samples that num_samples ({num_samples}) are chosen from: it "
                    "must be at least num_samples, and the deterministic forecast has nothing to choose from"
                )
            drawn = self.predict(
                observed, pool, anchor_prefix=anchor_prefix, neighbours=neighbours, **sampling
            )
            return KEEP[keep](drawn, num_samples)
        if self.scale is None:
            raise ValueError("the forecaster is not fitted: call fit() first (its frame scale is unknown)")
        self.model.eval()
        if deterministic:
            shape = (observed.shape[0] * num_samples, self.source_rows, self.config.length)
            sampling["noise"] = torch.zeros(shape)
        return self.draw(observed, num_samples, anchor_prefix, neighbours, **sampling)

    def draw(
        self,
        observed: Tensor,
        num_samples: int,
        anchor_prefix: bool = True,
        neighbours: Tensor | None = None,
        grad: bool = False,
        init: Tensor | None = None,
        **sampling,
    ) -> Tensor:
        """:meth:`predict`'s sampled futures ``(B, num_samples, C, T_pred)``, unchecked; with ``grad``,
        differentiable in the flow's (and the residual correction's) weights. A sampler tuned on
        fixed source draws (``noise_bank``) starts every window's samples from the first
        ``num_samples`` of them, scaled by ``temperature`` as fresh draws would be. ``init``: guessed
        futures, one per sample, that the flow starts from at ``init_time`` (:meth:`predict`)."""
        if self.noise_bank is not None and "noise" not in sampling:
            temperature = sampling.pop("temperature", 1.0)
            sampling["noise"] = self.source_draws(len(observed), num_samples, temperature).to(observed)
        padded = torch.cat([observed, observed[..., -1:].expand(-1, -1, self.pred_len)], dim=-1)
        with torch.no_grad():
            if init is not None:
                sampling["init"] = self.flow_point(observed, init)
            y, valid, cond = self.encode(padded, neighbours)
            # a guess's chain, inferred from its whole window, says the prefix already; the prefix's own
            # chain fixed in the first slots would shift the guess's atoms off their steps
            if anchor_prefix and not (init is not None and self.method == "sfm"):
                if self.method == "sfm":
                    valid[:, self.obs_len :] = False
                    sampling["known"] = self.model.infer_placement(y, valid, sample=False)
                else:
                    sampling["known"] = y  # the future part is padding; known_mask leaves it to the flow
                steps = torch.arange(self.config.length)
                sampling["known_mask"] = (steps < self.obs_len)[None, None].expand(len(y), 1, -1)
        gen = self.model.generate(cond, num_samples, grad=grad, **sampling)  # (B, S, C, L)
        return self.to_world(gen, observed)[..., self.obs_len :]

    def source_draws(self, prefixes: int, num_samples: int, temperature: float = 1.0) -> Tensor:
        """The flow's source draws ``Z_0`` ``(prefixes * num_samples, rows, L)``, samples of one prefix
        consecutive, with std ``temperature * sigma``: the first ``num_samples`` of the fixed draws
        the sampler was tuned on (:attr:`noise_bank`) for every prefix, fresh draws without them."""
        scale, bank = temperature * self.config.sigma, self.noise_bank
        if bank is None:
            return scale * torch.randn(prefixes * num_samples, self.source_rows, self.config.length)
        if num_samples > len(bank):
            raise ValueError(
                f"this sampler was tuned on {len(bank)} fixed source draws (tune_best_of(fixed_noise=True)): "
                f"ask for at most {len(bank)} samples, not {num_samples}"
            )
        return scale * bank[:num_samples].repeat(prefixes, 1, 1)

    def flow_point(self, observed: Tensor, futures: Tensor) -> Tensor:
        """Futures ``(B, S, C, T_pred)`` of the prefixes ``observed`` ``(B, C, T_obs)`` as points of the
        flow's space ``(B * S, rows, L)``, samples of one prefix consecutive: for sfm the placement
        the dictionary side infers for each whole window (which chain of atoms says it), for dense its
        model-frame coordinates. What :func:`lerobot_sfm.model.sample_flow`'s ``init`` takes."""
        b, c = observed.shape[:2]
        if futures.dim() != 4 or futures.shape[0] != b or futures.shape[2:] != (c, self.pred_len):
            raise ValueError(
                f"init must be (B, num_samples, C, T_pred) = ({b}, S, {c}, {self.pred_len}) futures of the "
                f"observed prefixes, got {tuple(futures.shape)}"
            )
        check_finite("init", futures)
        s = futures.shape[1]
        windows = torch.cat([observed[:, None].expand(-1, s, -1, -1), futures], -1).flatten(0, 1)
        y, valid = self.to_model(windows)
        if self.method == "sfm":
            return self.model.infer_placement(y, valid, sample=False)
        return y

    def tune_best_of(
        self,
        windows: Tensor,
        steps: int = 600,
        k: int = 20,
        batch_size: int = 32,
        lr: float = 2e-4,
        sample_steps: int | None = None,
        seed: int = 0,
        progress: bool = True,
        rotate: bool = False,
        neighbours: Tensor | None = None,
        per_pace: bool = False,
        fixed_noise: bool = False,
        sequence_gradient: str | None = None,
        targets: Callable[[Tensor], Tensor] | None = None,
        pull: str = "gradient",
    ) -> list[dict[str, float]]:
        """After :meth:`fit`: train the sampler on its own best of ``k`` draws (physical windows
        ``(N, C, T_obs + T_pred)``).

        Each step draws ``k`` futures per window exactly as :meth:`predict` does (the prefix
        anchored, ``sample_steps`` Euler steps, default the config's), differentiably, and
        minimises ``min_k ADE + min_k FDE`` in physical units: only the draw nearest the truth is
        pulled towards it, so the others are free to cover other futures. This is the variety
        loss of Social GAN (Gupta et al., CVPR 2018) and the implicit maximum likelihood
        estimation that MoFlow (Fu et al., CVPR 2025) trains its one-step sampler with: the
        objective of the best-of-``k`` metric itself, where flow matching fits the distribution.
        sfm's dictionary and placement encoder stay as fitted (every forecast is still a
        composition of the same atoms): the flow learns, through the thresholded events'
        straight-through gradients (a sequence flow's through its slots' atom probabilities),
        where to place them, and the residual correction what to add.
        ``sample_steps`` becomes the config's, so :meth:`predict` samples as tuned. ``rotate``
        turns every window (and its neighbours) about its anchor by a random angle, as in :meth:`fit`.
        ``per_pace`` (with ``pace``) measures each window's distances in units of its walker's own
        pace (the factor :meth:`canonical` divides it by) instead of metres, so a slow walker's miss
        weighs as much as a fast one's.
        ``fixed_noise`` draws ``k`` source draws once (seeded) and starts every window's ``k`` samples
        from them, in tuning and in every later :meth:`predict` (``noise_bank``, saved with the
        model): the sampler becomes ``k`` deterministic forecasters of the prefix that can share
        out the futures between them, as the ``k`` heads of LED's initializer do, where fresh
        draws at every step only let it learn a spread that covers well on average. Without it, a
        sampler tuned on fixed draws before goes on with them.
        ``sequence_gradient`` (a sequence flow's; default the config's) says how its chain passes
        the gradient (``SFMModelConfig.sequence_gradient``), and becomes the config's.
        ``targets`` maps a batch of training windows ``(B, C, T_obs + T_pred)`` to the futures ``(B, J,
        C, T_pred)`` their draws answer for in place of each window's own future (physical units; e.g.
        its own future and a teacher's forecasts of its prefix, as MoFlow's one-step student is
        distilled from its teacher's samples by IMLE; called on each batch before it is turned, so
        a teacher costs only the windows the tuning visits): the loss is the mean over a window's
        ``J`` targets of the draw nearest each (``min_k ADE + min_k FDE`` per target), so ``J``
        futures pull ``J`` draws, where the window's own future pulls one.

        Measured on B2 (``docs/benchmarks.md``, 600 steps at lr 2e-4 after the pace table's fits):
        sfm's average falls from 0.341/0.587 to 0.313/0.542 m (ETH, UNIV and ZARA1 better, HOTEL
        and ZARA2 slightly worse, and dense's rows move the same way); ``per_pace`` changes nothing
        there; ``fixed_noise`` takes sfm on to 0.301/0.515 (ZARA1, ZARA2 and UNIV better, ETH and
        HOTEL a little worse) and dense from 0.283/0.513 to 0.253/0.436 (better on every scene).
        A sequence flow with ``fixed_noise`` goes the other way, 0.305/0.495 to 0.318/0.543 (ETH
        and HOTEL worse, the rest within 5 %), and ``sequence_gradient="chain"`` (which sees that
        another atom's width moves every later onset) only narrows that: 2 % / 5 % closer than the
        slots' on ETH, HOTEL and ZARA1, still further than untuned. With B2's ``nearest futures``
        as ``targets`` beside each window's own future (``--tune-nearest``) both samplers end further
        than tuned on their own futures (dense's ZARA1 0.250/0.487 against 0.223/0.416).

        ``pull`` says how the nearest draw is pulled to the truth. ``"gradient"`` (above) backpropagates
        the miss through the sampler's steps. ``"coupling"`` passes no gradient through the samples:
        each step picks, without gradients, the source draw whose sample lands nearest the window's
        future (least ADE + FDE), and trains the flow's own objective (:meth:`fit`'s, the residual
        correction's included) on that window with that draw as its ``Z_0``, so the flow learns a path
        from the winning draw to the truth: IMLE's pull written as flow matching with a learned
        coupling, as rectified flow's reflow trains on couplings it drew. No straight-through
        estimate is needed, so a placement flow's tiling chain and a sequence flow's discrete slots
        tune alike, and a step costs ``k`` draws' forward passes and one training step. Measured on
        B2 in the walker's frame (600 steps at lr 2e-4 from fixed draws): it takes the tiling
        placement flow's ZARA1 from 0.365/0.592 to 0.339/0.563, leaves the sequence flow level over
        four scenes (0.293/0.498 against 0.296/0.480) and takes dense's ZARA1 only to 0.252/0.474,
        where the gradient takes the same fit to 0.210/0.395.
        """
        c = self.config
        if pull not in TUNE_PULLS:
            raise ValueError(f"unknown pull {pull!r}: use one of {TUNE_PULLS}")
        coupling = pull == "coupling"
        if coupling and (targets is not None or sequence_gradient is not None):
            raise ValueError(
                "pull='coupling' trains each window's nearest draw on its own future with no gradient "
                "through the samples: targets and sequence_gradient do not apply, leave them unset"
            )
        if (
            self.method == "sfm" and c.placement == "tiling" and c.flow_space != "sequence" and not coupling
        ):  # refused before anything changes
            raise ValueError(
                "tune_best_of pulls the sampled events by their straight-through gradients, and a "
                "placement flow's tiling chain (a discrete search for the chain nearest its endpoint) "
                "passes none: tune it with pull='coupling', or a model with placement='encoder' or "
                "flow_space='sequence'"
            )
        if self.scale is None:
            raise ValueError("tune_best_of tunes a fitted sampler: call fit() first")
        if k < 2:
            raise ValueError(f"k must be >= 2 (the draws the best is taken over), got {k}")
        self._check(windows, self.obs_len + self.pred_len, "training windows")
        if sample_steps is not None and sample_steps < 1:
            raise ValueError(f"sample_steps must be >= 1, got {sample_steps}")
        if sequence_gradient is not None and (self.method != "sfm" or c.flow_space != "sequence"):
            raise ValueError(
                "sequence_gradient is how a sequence flow's chain passes gradients: leave it unset"
            )
        if sequence_gradient is not None and sequence_gradient not in SEQUENCE_GRADIENTS:
            raise ValueError(
                f"sequence_gradient must be one of {SEQUENCE_GRADIENTS}, got {sequence_gradient!r}"
            )
        if rotate and self.config.channels < 2:
            raise ValueError(f"rotate needs at least 2 coordinates (a plane), got {self.config.channels}")
        if per_pace and not self.pace:
            raise ValueError(
                "per_pace measures distances in each walker's pace: make the Forecaster with pace=True"
            )
        if targets is not None:  # the first window's, to refuse a bad teacher before anything changes
            self._check_targets(targets(windows[:1]), 1)
        if neighbours is not None and len(neighbours) != len(windows):
            raise ValueError(
                f"neighbours must hold one row per training window ({len(windows)}), got {len(neighbours)}"
            )
        first = None if neighbours is None else neighbours[:1]
        self.neighbour_frame(first, windows[:1, :, : self.obs_len])  # the same errors as predict's
        if sample_steps is not None:  # set once the input is known to be good: a refused call changes nothing
            self.config.sample_steps = sample_steps
        if sequence_gradient is not None:
            self.config.sequence_gradient = sequence_gradient
        if fixed_noise:
            bank = torch.Generator().manual_seed(seed + 3)
            self.noise_bank = torch.randn(k, self.source_rows, self.config.length, generator=bank)
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed + 1)
        turns = torch.Generator().manual_seed(seed + 2)
        # sfm's dictionary side stays as fitted: the atoms, and the placement that says each window
        sides = (self.model.dictionary, self.model.placement) if self.method == "sfm" else ()
        fixed = [p for side in sides if side is not None for p in side.parameters()]
        for p in fixed:
            p.requires_grad_(False)

        def loss_fn(step: int):
            idx = torch.randint(len(windows), (batch_size,), generator=gen)
            w, around = windows[idx], None if neighbours is None else neighbours[idx]
            truth = w[:, None, :, self.obs_len :] if targets is None else targets(w)  # (B, J, C, T_pred)
            if targets is not None:
                self._check_targets(truth, batch_size)
            if rotate:
                anchor = w[:, :, self.anchor_index, None]
                turn = torch.rand(batch_size, generator=turns) * 2 * math.pi
                w = rotate_plane(w - anchor, turn) + anchor
                j = truth.shape[1]  # the targets turn about the same anchor
                turned = rotate_plane((truth - anchor[:, None]).flatten(0, 1), turn.repeat_interleave(j))
                truth = turned.view(truth.shape) + anchor[:, None]
                if around is not None:  # the neighbours turn about the same anchor
                    rel = (around - anchor[:, None]).flatten(0, 1)
                    turned = rotate_plane(rel, turn.repeat_interleave(around.shape[1]))
                    around = turned.view(around.shape) + anchor[:, None]
            observed = w[..., : self.obs_len]
            sources = {"noise": self.source_draws(batch_size, k).to(w)} if coupling else {}
            futures = self.draw(observed, k, neighbours=around, grad=not coupling, **sources)
            # (B, K, J, T_pred): every draw's distance to every target at every step
            dist = (futures[:, :, None] - truth[:, None]).pow(2).sum(3).clamp(min=1e-12).sqrt()
            if per_pace:
                dist = dist / self.canonical(observed)[1][:, None, None, None]
            min_ade, min_fde = dist.mean(-1).amin(1).mean(-1), dist[..., -1].amin(1).mean(-1)
            if not coupling:
                return min_ade + min_fde, {"min_ade": min_ade, "min_fde": min_fde}
            nearest = (dist.mean(-1) + dist[..., -1])[..., 0].argmin(1)  # (B,): each window's winning draw
            z0 = sources["noise"].view(batch_size, k, *sources["noise"].shape[1:])[
                torch.arange(batch_size), nearest
            ]
            y, valid, cond = self.encode(w, around)
            loss, parts = self.model.loss(y, valid, cond, noise=z0)
            return loss, {**parts, "min_ade": min_ade, "min_fde": min_fde}

        try:
            history = fit(
                self.model, loss_fn, steps, lr=lr, progress=progress, desc=f"{self.method} best-of-{k}"
            )
        finally:
            for p in fixed:
                p.requires_grad_(True)
        self.model.eval()
        return history

    def _check_targets(self, targets: Tensor, windows: int) -> None:
        shape = (windows, self.config.channels, self.pred_len)
        if targets.dim() != 4 or (len(targets), *targets.shape[2:]) != shape:
            raise ValueError(
                f"targets must map {windows} windows to ({windows}, J, {shape[1]}, {shape[2]}) futures, "
                f"got {tuple(targets.shape)}"
            )
        check_finite("targets", targets)

    def save(self, path: str | Path, **extra: object) -> None:
        """Write the fitted forecaster (method, split, frame, scale, config, weights) to one file.

        ``extra`` (plain Python values) is stored beside it and comes back from :meth:`load`.
        """
        if self.scale is None:
            raise ValueError("the forecaster is not fitted: call fit() before save()")
        config = asdict(self.config)
        for key in ("channels", "length", "cond_dim"):  # the constructor derives these
            config.pop(key)
        blob = {
            "format": "lerobot_sfm.Forecaster/1",
            "channels": self.config.channels,
            "obs_len": self.obs_len,
            "pred_len": self.pred_len,
            "frame": self.frame,
            "scale": self.scale,
            "heading": self.heading,
            "pace_ref": self.pace_ref,
            "pace_floor": self.pace_floor,
            "neighbours": self.neighbours,
            "neighbour_scale": self.neighbour_scale,
            "noise_bank": self.noise_bank,
            "method": self.method,
            "config": config,
            "state": self.model.state_dict(),
            "extra": extra,
        }
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(blob, tmp)
        tmp.replace(path)  # a killed run never leaves a half-written file under the real name

    @classmethod
    def load(cls, path: str | Path) -> tuple[Forecaster, dict]:
        """A forecaster written by :meth:`save`, ready to predict, and the ``extra`` saved with it."""
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            if blob.get("format") != "lerobot_sfm.Forecaster/1":
                raise KeyError("format")
            f = cls(
                blob["channels"],
                blob["obs_len"],
                blob["pred_len"],
                frame=blob["frame"],
                scale=blob["scale"],
                method=blob["method"],
                heading=blob.get("heading", False),  # files saved before the options have none
                pace=blob.get("pace_ref") is not None,
                pace_floor=blob.get("pace_floor", PACE_FLOOR),
                neighbours=blob.get("neighbours", 0),
                **blob["config"],
            )
            f.pace_ref = blob.get("pace_ref")
            f.neighbour_scale = blob.get("neighbour_scale")
            f.noise_bank = blob.get("noise_bank")
            f.model.load_state_dict(blob["state"])
        except Exception as err:
            raise ValueError(
                f"{path} is not a readable saved Forecaster ({type(err).__name__}: {err}); "
                "it may be truncated or from another program: fit the model again and save it"
            ) from err
        f.model.eval()
        return f, blob["extra"]

    @torch.no_grad()
    def reconstruct(self, windows: Tensor) -> tuple[Tensor, Tensor]:
        """Dictionary-side reconstruction of physical windows and their binary placements."""
        if self.method != "sfm":
            raise ValueError(
                f"reconstruct needs a primitive dictionary; method={self.method!r} has none (use method='sfm')"
            )
        self._check(windows, self.obs_len + self.pred_len, "windows")
        y, valid = self.to_model(windows)
        events = self.model.infer_placement(y, valid, sample=False)
        y_hat, _ = self.model.compose(events)
        return self.to_world(y_hat[:, None], windows[..., : self.obs_len])[:, 0], events

    @torch.no_grad()
    def composition_errors(self, windows: Tensor, chunk: int = 4096) -> tuple[Tensor, Tensor]:
        """Per-window ADE and FDE ``(W,)`` over the predicted steps of each window's own composition:
        the placement inferred from the whole window, its future included, and no residual correction.

        Not a forecast (it reads the future): how well the dictionary side says the windows. Not a
        strict floor under the forecasts either: the residual correction, or a sampled placement
        better than the inferred one, can go below it. ``chunk`` windows are composed at a time.
        """
        ades, fdes = [], []
        for i in range(0, len(windows), chunk):
            part = windows[i : i + chunk]
            composed = self.reconstruct(part)[0][..., self.obs_len :]
            ades.append(ade(composed, part[..., self.obs_len :]))
            fdes.append(fde(composed, part[..., self.obs_len :]))
        return torch.cat(ades), torch.cat(fdes)
