"""Any feature of a LeRobotDataset (v3.0) as per-episode tracks ``(C, T_i)``.

The source is a local dataset root (a folder with ``meta/info.json``) or a Hub repo id. A Hub id is
fetched with ``huggingface_hub.snapshot_download`` (metadata and parquet only; honours
``HF_HUB_OFFLINE=1``, then only the local cache is used) or, with ``streaming=True``, its parquet files are
read over ``hf://`` without downloading the whole repo. Numeric features are read from the parquet
directly. Video features are decoded with LeRobot's video decoder, from the mp4 files ``info.json``
declares; when those files are absent a ``ValueError`` names them (a dataset can ship without videos).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch import Tensor


@dataclass
class EpisodeTracks:
    """Per-episode tracks of one feature.

    Attributes:
        tracks: one tensor per episode, feature dims first and time last: ``(C, T_i)`` for a vector
            feature (a scalar gives ``C = 1``), ``(3, H, W, T_i)`` for a camera.
        episode_index: the dataset's episode index of each track.
        feature: the feature name; ``names``: its per-channel names when ``info.json`` gives them.
        fps: the dataset's frame rate.
    """

    tracks: list[Tensor]
    episode_index: list[int]
    feature: str
    names: list[str] | None
    fps: float

    def __len__(self) -> int:
        return len(self.tracks)

    @property
    def num_frames(self) -> int:
        return sum(int(t.shape[-1]) for t in self.tracks)


def _resolve(source: str | Path, revision: str | None, streaming: bool) -> tuple[str, object]:
    """``(root, filesystem)``: a local path with ``None``, or an ``hf://`` path with an ``HfFileSystem``."""
    if Path(source).is_dir():
        return str(source), None
    repo_id = str(source)
    if isinstance(source, Path) or repo_id.startswith((".", "/", "~")) or repo_id.count("/") != 1:
        raise FileNotFoundError(
            f"LeRobot dataset folder {source} not found (and it is not a Hub id 'owner/name')"
        )
    if streaming:
        from huggingface_hub import HfFileSystem

        rev = f"@{revision}" if revision else ""
        return f"datasets/{repo_id}{rev}", HfFileSystem()
    from huggingface_hub import snapshot_download

    try:
        root = snapshot_download(
            repo_id, repo_type="dataset", revision=revision, allow_patterns=["meta/**", "data/**"]
        )
    except Exception as err:  # offline without a cached copy, unknown repo, no network
        raise FileNotFoundError(
            f"{source!r} is neither a local LeRobot dataset folder nor a Hub dataset that could be fetched "
            f"(HF_HUB_OFFLINE={os.environ.get('HF_HUB_OFFLINE', '0')}): {err}"
        ) from err
    return root, None


def _open(fs, path: str, mode: str = "rb"):
    return fs.open(path, mode) if fs is not None else open(path, mode)


def _read_info(root: str, fs) -> dict:
    with _open(fs, f"{root}/meta/info.json", "r") as f:
        return json.load(f)


def _read_parquets(root: str, fs, sub: str, columns: list[str] | None) -> pd.DataFrame:
    if fs is not None:
        files = sorted(fs.glob(f"{root}/{sub}/*/*.parquet"))
    else:
        files = sorted(str(p) for p in Path(root, sub).glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"no parquet files under {root}/{sub}")
    frames = []
    for path in files:
        with _open(fs, path) as f:
            frames.append(pd.read_parquet(f, columns=columns))
    return pd.concat(frames, ignore_index=True)


def lerobot_features(source: str | Path, revision: str | None = None, streaming: bool = False) -> dict:
    """The ``features`` of a dataset's ``info.json``."""
    root, fs = _resolve(source, revision, streaming)
    return _read_info(root, fs)["features"]


def load_lerobot_tracks(
    source: str | Path,
    feature: str = "observation.state",
    episodes: list[int] | None = None,
    revision: str | None = None,
    streaming: bool = False,
) -> EpisodeTracks:
    """Feature ``feature`` of every episode (or of ``episodes``) of a LeRobotDataset, time last.

    Raises ``KeyError`` for a feature the dataset does not declare and ``ValueError`` for a video
    feature whose mp4 files are missing.
    """
    root, fs = _resolve(source, revision, streaming)
    info = _read_info(root, fs)
    features = info["features"]
    if feature not in features:
        raise KeyError(f"feature {feature!r} not in the dataset; it declares {sorted(features)}")
    spec = features[feature]
    fps = float(info.get("fps", 0))
    names = spec.get("names") if isinstance(spec.get("names"), list) else None
    if spec["dtype"] in ("video", "image"):
        return _camera_tracks(root, fs, info, feature, episodes, fps)

    data = _read_parquets(root, fs, "data", ["episode_index", "frame_index", feature])
    if episodes is not None:
        data = data[data["episode_index"].isin(episodes)]
    data = data.sort_values(["episode_index", "frame_index"], kind="stable")
    tracks, index = [], []
    for ep, rows in data.groupby("episode_index", sort=True):
        values = np.stack([np.asarray(v, dtype=np.float64).reshape(-1) for v in rows[feature].to_numpy()])
        dtype = torch.float32 if np.issubdtype(np.dtype(spec["dtype"]), np.floating) else torch.float64
        tracks.append(torch.as_tensor(values.T.copy(), dtype=dtype))
        index.append(int(ep))
    if episodes is not None:
        missing = sorted(set(episodes) - set(index))
        if missing:
            raise ValueError(
                f"episodes {missing} not found in the dataset ({info.get('total_episodes')} episodes)"
            )
    return EpisodeTracks(tracks, index, feature, names, fps)


def _camera_tracks(
    root: str, fs, info: dict, feature: str, episodes: list[int] | None, fps: float
) -> EpisodeTracks:
    spec = info["features"][feature]
    if spec["dtype"] == "image":
        raise ValueError(
            f"feature {feature!r} is an image feature stored in parquet; read it with LeRobotDataset"
        )
    meta = _read_parquets(root, fs, "meta/episodes", None).sort_values("episode_index")
    if episodes is not None:
        meta = meta[meta["episode_index"].isin(episodes)]
    template = info.get("video_path")
    if not template:
        raise ValueError(f"feature {feature!r} is a video but info.json has no video_path")
    paths = {}
    for _, row in meta.iterrows():
        rel = template.format(
            video_key=feature,
            chunk_index=int(row[f"videos/{feature}/chunk_index"]),
            file_index=int(row[f"videos/{feature}/file_index"]),
        )
        paths[int(row["episode_index"])] = f"{root}/{rel}"
    exists = fs.exists if fs is not None else os.path.exists
    missing = sorted({p for p in paths.values() if not exists(p)})
    if missing:
        raise ValueError(
            f"video feature {feature!r} cannot be read: {len(missing)} video file(s) declared in info.json are "
            f"missing from the dataset (videos missing: {', '.join(missing)}); numeric features still work"
        )
    if fs is not None:
        raise ValueError(
            "decoding video features of a streamed dataset is not supported; download it instead"
        )
    from lerobot.datasets.video_utils import decode_video_frames

    data = _read_parquets(root, fs, "data", ["episode_index", "frame_index", "timestamp"])
    tracks, index = [], []
    for _, row in meta.iterrows():
        ep = int(row["episode_index"])
        ts = data[data["episode_index"] == ep].sort_values("frame_index")["timestamp"].to_numpy()
        start = float(row[f"videos/{feature}/from_timestamp"])
        frames = decode_video_frames(paths[ep], [start + float(t) for t in ts], tolerance_s=0.5 / fps)
        tracks.append(frames.permute(1, 2, 3, 0).contiguous())  # (T, 3, H, W) -> (3, H, W, T)
        index.append(ep)
    return EpisodeTracks(tracks, index, feature, spec.get("names"), fps)
