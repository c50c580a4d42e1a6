"""3-D trajectories in the 3DMoTraj layout, and EuRoC MAV ground truth converted to it.

Layout: ``<root>/<scenario>/{train,val,test}/*.txt``, tab-separated ``frame agent_id x y z``. Protocol:
8 observed + 12 predicted points, stride 1, contiguous frames, best-of-20 ADE/FDE.

3DMoTraj itself cannot be downloaded from these machines; :func:`euroc_to_motraj3d` writes a real 3-D
stand-in: the EuRoC V1_02 ground-truth flight (200 Hz) linearly resampled to 2 Hz, cut into fragments of
``fragment_length`` points, the fragments split 1:1:1 at random with a fixed seed (by fragment, so no
window crosses splits). Frame ids are 2 Hz sample indices from the start of the flight (step 1).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .eth_ucy import SPLITS, AgentTracks, read_track_folder, tracks_to_windows
from .pusht import shared_data_dir
from .windows import split_tracks

OBS, PRED = 8, 12


def list_scenarios(root: str | Path) -> list[str]:
    """Scenario folders under ``root`` (those with a ``train``, ``val`` or ``test`` folder)."""
    root = Path(root)
    return sorted(p.name for p in root.iterdir() if p.is_dir() and any((p / s).is_dir() for s in SPLITS))


def read_motraj3d(root: str | Path, scenario: str, split: str = "test") -> AgentTracks:
    """All agent tracks ``(3, T_i)`` of every ``.txt`` file in ``<root>/<scenario>/<split>``, with frame ids."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {SPLITS}")
    folder = Path(root) / scenario / split
    if not folder.is_dir():
        raise FileNotFoundError(f"3DMoTraj folder {folder} not found")
    return read_track_folder(folder, 3)


def motraj3d_windows(
    root: str | Path,
    scenario: str,
    split: str = "test",
    obs: int = OBS,
    pred: int = PRED,
    stride: int = 1,
    frame_step: float | None = None,
) -> tuple[Tensor, Tensor]:
    """Contiguous windows ``(W, 3, obs + pred)`` and the track of each; ``frame_step`` inferred if ``None``."""
    return tracks_to_windows(read_motraj3d(root, scenario, split), obs + pred, stride, frame_step)


def _fmt_frame(f: float) -> str:
    return str(int(f)) if float(f).is_integer() else repr(float(f))


def write_track_file(path: str | Path, tracks: AgentTracks, decimals: int = 6) -> None:
    """Write tracks as tab-separated ``frame agent_id c_1 .. c_C`` rows, sorted by frame then agent."""
    rows = []
    for track, frames, agent in zip(tracks.tracks, tracks.frames, tracks.agent_ids, strict=True):
        coords = np.asarray(track, dtype=np.float64).T
        for f, c in zip(np.asarray(frames, dtype=np.float64), coords, strict=True):
            rows.append((float(f), int(agent), c))
    rows.sort(key=lambda r: (r[0], r[1]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        for f, a, c in rows:
            fh.write("\t".join([_fmt_frame(f), str(a), *(f"{v:.{decimals}f}" for v in c)]) + "\n")


def write_motraj3d(
    root: str | Path, scenario: str, splits: dict[str, AgentTracks], stem: str | None = None
) -> None:
    """Write ``{split: tracks}`` as ``<root>/<scenario>/<split>/<stem>.txt`` (stem defaults to the scenario)."""
    for split, tracks in splits.items():
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; choose from {SPLITS}")
        write_track_file(Path(root) / scenario / split / f"{stem or scenario}.txt", tracks)


def default_euroc_csv() -> Path:
    return shared_data_dir() / "euroc" / "V102_groundtruth.csv"


def read_euroc_groundtruth(path: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """EuRoC ground truth: times in seconds from the first row ``(N,)`` and positions ``(N, 3)`` in metres."""
    path = Path(path) if path is not None else default_euroc_csv()
    if not path.exists():
        raise FileNotFoundError(
            f"EuRoC ground truth not found at {path}; set SFM_SHARED_DATA or pass its path"
        )
    data = np.loadtxt(path, delimiter=",", comments="#", dtype=np.float64, ndmin=2)
    if data.shape[1] < 4:
        raise ValueError(f"{path}: expected timestamp, p_x, p_y, p_z columns, got {data.shape[1]} columns")
    t_ns = data[:, 0].astype(np.int64)
    order = np.argsort(t_ns, kind="stable")
    t = (t_ns[order] - t_ns[order[0]]) * 1e-9
    return t, data[order, 1:4]


def resample(t: np.ndarray, xyz: np.ndarray, hz: float, offset_s: float = 0.0) -> np.ndarray:
    """Linear interpolation of ``xyz`` ``(N, 3)`` at ``offset_s + k / hz`` inside ``[t[0], t[-1]]``, ``(K, 3)``."""
    n = int(np.floor((t[-1] - t[0] - offset_s) * hz + 1e-9)) + 1
    grid = t[0] + offset_s + np.arange(n) / hz
    return np.stack([np.interp(grid, t, xyz[:, d]) for d in range(xyz.shape[1])], axis=1)


def euroc_to_motraj3d(
    csv_path: str | Path | None,
    out_root: str | Path,
    scenario: str = "euroc_v102",
    hz: float = 2.0,
    fragment_length: int = 28,
    fractions: tuple[float, float, float] = (1 / 3, 1 / 3, 1 / 3),
    seed: int = 0,
    phases: int = 1,
) -> dict[str, int]:
    """Write EuRoC ground truth in the 3DMoTraj layout; returns the number of fragments per split.

    The flight is resampled to ``hz``, cut into consecutive non-overlapping fragments of
    ``fragment_length`` points (the tail shorter than that is dropped), and the fragments are split by
    ``fractions`` at random with ``seed``. Each fragment is one agent. ``phases > 1`` also writes the
    fragment resampled at ``phases`` evenly spaced sub-sample time offsets, as extra agents of the same
    split (more windows, still no leak across splits). V1_02 lasts 83.5 s: 168 points at 2 Hz, 6 fragments
    of 28 points, split 2/2/2, 9 windows of 20 points each.
    """
    t, xyz = read_euroc_groundtruth(csv_path)
    if fragment_length < 2:
        raise ValueError("fragment_length must be at least 2")
    base = resample(t, xyz, hz)
    n_frag = len(base) // fragment_length
    if n_frag < len(fractions):
        raise ValueError(
            f"{len(base)} points at {hz} Hz give {n_frag} fragments of {fragment_length}: too few to split"
        )
    parts = split_tracks(n_frag, fractions, seed=seed)
    streams = [resample(t, xyz, hz, offset_s=p / (phases * hz)) for p in range(phases)]
    splits: dict[str, AgentTracks] = {}
    for split, idx in zip(SPLITS, parts, strict=True):
        out = AgentTracks()
        for i in sorted(idx.tolist()):
            frames = torch.arange(i * fragment_length, (i + 1) * fragment_length, dtype=torch.float64)
            for p, stream in enumerate(streams):
                seg = stream[i * fragment_length : (i + 1) * fragment_length]
                if len(seg) < fragment_length:
                    continue  # a phase-shifted stream can be one point shorter at the end
                out.tracks.append(torch.as_tensor(seg.T.copy(), dtype=torch.float32))
                out.frames.append(frames)
                out.agent_ids.append(i * phases + p)
                out.files.append("")
        splits[split] = out
    write_motraj3d(out_root, scenario, splits)
    return {split: len(idx) for split, idx in zip(SPLITS, parts, strict=True)}
