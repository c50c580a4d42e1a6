"""ETH/UCY pedestrian trajectories (ETH, HOTEL, UNIV, ZARA1, ZARA2), the standard forecasting benchmark.

Layout: ``<root>/<scene>/{train,val,test}/*.txt``, tab-separated ``frame ped_id x y`` in metres at 2.5 Hz
(frame ids step by 10), the usual leave-one-scene-out split. The protocol BENCHMARKS.md gives for LED and
MoFlow cuts every pedestrian's track into windows of 20 consecutive frames (8 observed + 12 predicted),
stride 1, keeping only windows whose frames are contiguous. Test-window counts under it, over all files of ``<scene>/test``:
ETH 364, HOTEL 1197, UNIV 24334, ZARA1 2356, ZARA2 5910.

Social-GAN's loader additionally drops a window when fewer than two pedestrians are present at all 20 of
its frames (``min_ped=1``); ``social_gan=True`` applies that filter and gives ETH 181, HOTEL 1053,
UNIV 24334, ZARA1 2253, ZARA2 5833. (MoFlow's released code scores its student on this version:
``docs/benchmarks.md``, "the published rows' protocol".)

The generic reader :func:`read_track_file` (``frame agent x y [z ...]``) is shared with the 3DMoTraj layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .pusht import shared_data_dir
from .windows import make_windows

SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
SPLITS = ("train", "val", "test")
FRAME_STEP = 10
OBS, PRED = 8, 12
TEST_WINDOWS = {"eth": 364, "hotel": 1197, "univ": 24334, "zara1": 2356, "zara2": 5910}
TEST_WINDOWS_SOCIAL_GAN = {"eth": 181, "hotel": 1053, "univ": 24334, "zara1": 2253, "zara2": 5833}


@dataclass
class AgentTracks:
    """Per-agent tracks read from ``frame agent_id coords...`` text files.

    Attributes:
        tracks: ``(C, T_i)`` float32 positions, one per (file, agent), sorted by frame.
        frames: ``(T_i,)`` float64 frame ids of each track.
        agent_ids: the agent id of each track inside its file.
        files: the file each track comes from (ids repeat across files, so a track is (file, agent)).
    """

    tracks: list[Tensor] = field(default_factory=list)
    frames: list[Tensor] = field(default_factory=list)
    agent_ids: list[int] = field(default_factory=list)
    files: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.tracks)

    def extend(self, other: AgentTracks) -> None:
        self.tracks += other.tracks
        self.frames += other.frames
        self.agent_ids += other.agent_ids
        self.files += other.files


def read_track_file(path: str | Path, num_coords: int) -> AgentTracks:
    """Read one whitespace/tab-separated ``frame agent_id c_1 .. c_num_coords`` file into per-agent tracks."""
    path = Path(path)
    data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if data.size == 0:
        return AgentTracks()
    if data.shape[1] != 2 + num_coords:
        raise ValueError(
            f"{path}: expected {2 + num_coords} columns (frame, agent_id, {num_coords} coordinates), "
            f"got {data.shape[1]}"
        )
    order = np.lexsort((data[:, 0], data[:, 1]))  # by agent, then frame (stable)
    data = data[order]
    agents, starts = np.unique(data[:, 1], return_index=True)
    ends = [*starts[1:], len(data)]
    out = AgentTracks()
    for agent, s, e in zip(agents, starts, ends, strict=True):
        rows = data[s:e]
        if len(np.unique(rows[:, 0])) != len(rows):
            raise ValueError(f"{path}: agent {agent:g} has several rows for the same frame")
        out.tracks.append(torch.as_tensor(rows[:, 2:].T.copy(), dtype=torch.float32))
        out.frames.append(torch.as_tensor(rows[:, 0].copy(), dtype=torch.float64))
        out.agent_ids.append(int(agent))
        out.files.append(str(path))
    return out


def default_eth_ucy_root() -> Path:
    return shared_data_dir() / "eth_ucy"


def read_eth_ucy(scene: str, split: str = "test", root: str | Path | None = None) -> AgentTracks:
    """All pedestrian tracks ``(2, T_i)`` of every file in ``<root>/<scene>/<split>``, with frame ids."""
    root = Path(root) if root is not None else default_eth_ucy_root()
    folder = root / scene / split
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {SPLITS}")
    if not folder.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        raise FileNotFoundError(f"ETH/UCY folder {folder} not found (scenes under {root}: {found})")
    return read_track_folder(folder, 2)


def read_track_folder(folder: Path, num_coords: int) -> AgentTracks:
    """Every ``*.txt`` track file of one split folder (ETH/UCY and 3DMoTraj share the layout)."""
    files = sorted(Path(folder).glob("*.txt"))
    if not files:
        raise FileNotFoundError(f"no .txt files in {folder}")
    out = AgentTracks()
    for f in files:
        out.extend(read_track_file(f, num_coords))
    return out


def _window_starts(tracks: AgentTracks, length: int, stride: int, frame_step: float) -> Tensor:
    """The first frame id of every contiguous window, in :func:`make_windows` order."""
    starts, _ = make_windows(
        [f[None] for f in tracks.frames], length, stride, times=tracks.frames, time_step=frame_step
    )
    return starts[:, 0, 0]


def _social_gan_keep(tracks: AgentTracks, owner: Tensor, starts: Tensor, length: int, step: float) -> Tensor:
    """Keep a window when at least two agents of its file are present at all of its ``length`` frames."""
    keep = torch.zeros(len(owner), dtype=torch.bool)
    for fname in sorted(set(tracks.files)):
        idx = [i for i, f in enumerate(tracks.files) if f == fname]
        frames = [tracks.frames[i].numpy() for i in idx]
        lo = min(float(f.min()) for f in frames)
        grid = [np.rint((f - lo) / step).astype(np.int64) for f in frames]
        n = int(max(g.max() for g in grid)) + 1
        present = np.zeros((len(idx), n + 1), dtype=np.int32)
        for j, g in enumerate(grid):
            present[j, g + 1] = 1
        cum = present.cumsum(1)  # cum[:, s] = frames present before grid slot s
        full = np.zeros(n, dtype=np.int64)  # agents present at every slot of the window starting at s
        if n >= length:
            full[: n - length + 1] = ((cum[:, length:] - cum[:, : n - length + 1]) == length).sum(0)
        in_file = torch.isin(owner, torch.tensor(idx))
        s = np.rint((starts[in_file].numpy() - lo) / step).astype(np.int64)
        keep[in_file] = torch.as_tensor(full[s] >= 2)
    return keep


def eth_ucy_windows(
    scene: str,
    split: str = "test",
    root: str | Path | None = None,
    obs: int = OBS,
    pred: int = PRED,
    stride: int = 1,
    social_gan: bool = False,
) -> tuple[Tensor, Tensor]:
    """Windows ``(W, 2, obs + pred)`` of contiguous frames (step 10) and the track index of each ``(W,)``.

    ``social_gan=True`` drops windows with fewer than two pedestrians present at all their frames.
    """
    tracks = read_eth_ucy(scene, split, root)
    return tracks_to_windows(tracks, obs + pred, stride, FRAME_STEP, social_gan=social_gan)


def tracks_to_windows(
    tracks: AgentTracks,
    length: int,
    stride: int = 1,
    frame_step: float | None = None,
    social_gan: bool = False,
) -> tuple[Tensor, Tensor]:
    """Contiguous ``length``-frame windows of :class:`AgentTracks` (``frame_step`` inferred when ``None``)."""
    if frame_step is None:
        frame_step = infer_frame_step(tracks)
    windows, owner = make_windows(tracks.tracks, length, stride, times=tracks.frames, time_step=frame_step)
    if social_gan:
        starts = _window_starts(tracks, length, stride, frame_step)
        keep = _social_gan_keep(tracks, owner, starts, length, frame_step)
        windows, owner = windows[keep], owner[keep]
    return windows, owner


def neighbour_prefixes(
    tracks: AgentTracks,
    length: int,
    obs: int,
    k: int,
    stride: int = 1,
    frame_step: float | None = None,
    social_gan: bool = False,
) -> Tensor:
    """The agents around every window of :func:`tracks_to_windows` (same arguments, same order):
    ``(W, k, C, obs)`` positions over the window's observed frames of the ``k`` other agents of its
    file nearest to its own agent at its last observed frame, nearest first; NaN where such an agent
    is absent at a frame, and in every slot past the agents present at that last frame.
    """
    if frame_step is None:
        frame_step = infer_frame_step(tracks)
    _, owner = make_windows(tracks.tracks, length, stride, times=tracks.frames, time_step=frame_step)
    starts = _window_starts(tracks, length, stride, frame_step)
    if social_gan:
        keep = _social_gan_keep(tracks, owner, starts, length, frame_step)
        owner, starts = owner[keep], starts[keep]
    channels = tracks.tracks[0].shape[0] if len(tracks) else 0
    out = torch.full((len(owner), k, channels, obs), float("nan"))
    for fname in sorted(set(tracks.files)):
        idx = [i for i, f in enumerate(tracks.files) if f == fname]
        lo = min(float(tracks.frames[i].min()) for i in idx)
        slots = [np.rint((tracks.frames[i].numpy() - lo) / frame_step).astype(np.int64) for i in idx]
        grid = np.full((len(idx), int(max(s.max() for s in slots)) + 1, channels), np.nan, dtype=np.float32)
        for j, (i, s) in enumerate(zip(idx, slots, strict=True)):
            grid[j, s] = tracks.tracks[i].numpy().T
        local = {i: j for j, i in enumerate(idx)}
        rows = torch.isin(owner, torch.tensor(idx)).nonzero()[:, 0].numpy()
        if not len(rows) or not k:
            continue
        me = np.array([local[int(owner[r])] for r in rows])
        first = np.rint((starts[rows].numpy() - lo) / frame_step).astype(np.int64)
        anchor = first + obs - 1
        others = grid[:, anchor]  # (A, W_file, C): every agent of the file at each window's anchor frame
        dist = np.sqrt(((others - others[me, np.arange(len(rows))][None]) ** 2).sum(-1))  # (A, W_file)
        dist[me, np.arange(len(rows))] = np.nan  # not its own neighbour
        dist = np.where(np.isnan(dist), np.inf, dist)
        nearest = np.argsort(dist, axis=0, kind="stable")[:k]  # (k', W_file), k' = min(k, A)
        steps = first[None, :, None] + np.arange(obs)[None, None]  # (1, W_file, obs)
        prefixes = grid[nearest[..., None], steps]  # (k', W_file, obs, C)
        absent = np.isinf(np.take_along_axis(dist, nearest, 0))  # fewer agents present than k'
        prefixes[absent] = np.nan
        out[torch.as_tensor(rows), : len(nearest)] = torch.as_tensor(prefixes.transpose(1, 0, 3, 2).copy())
    return out


def infer_frame_step(tracks: AgentTracks) -> float:
    """The most common difference between consecutive frame ids (the sampling step)."""
    diffs = torch.cat([f.diff() for f in tracks.frames if len(f) > 1])
    if not len(diffs):
        raise ValueError("cannot infer the frame step: no track has two frames")
    values, counts = diffs.unique(return_counts=True)
    return float(values[counts.argmax()])
