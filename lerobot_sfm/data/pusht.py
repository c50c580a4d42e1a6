"""PushT demonstrations from Diffusion Policy's replay zarr, as per-frame features.

The zarr (``pusht_cchi_v7_replay.zarr``, zarr v2) holds ``data/state`` ``(N, 5)`` = agent x, agent y,
block x, block y, block angle; ``data/action`` ``(N, 2)`` = target agent x, y in ``[0, 512]``; and
``meta/episode_ends`` ``(E,)``, exclusive ends. The 16-value environment state that gym-pusht's
``environment_state_agent_pos`` observation gives is the 8 keypoints of the T, computed from the block
pose by ``PushTEnv.get_keypoints``; :class:`PushTRenderer` computes them (and the 96x96 frame) the same
way, through gym-pusht itself, so that data and environment agree.

gym-pusht and zarr are imported lazily: this module stays importable without them.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ZARR_NAME = "pusht_cchi_v7_replay.zarr"
TASK = "Push the T-shaped block onto the T-shaped target."

# PushT is symmetric about the goal T's axis: the line through the goal (256, 256) at angle 3 pi / 4
# (the T's stem points along (-1, 1) at the goal angle pi / 4), which maps the square workspace onto
# itself too (walls at 5 and 506: one pixel off). A point (x, y) mirrors to (512 - y, 512 - x); the
# T's keypoints (``PushTEnv.get_keypoints``, in pymunk's vertex order) swap pairwise, left for right.
# tests/test_augment.py checks both against gym-pusht's own keypoints of mirrored poses.
MIRROR_LINE = (256.0, 256.0, -1.0, 1.0)
MIRROR_KEYPOINT_ORDER = (1, 0, 3, 2, 5, 4, 7, 6)
# The T's own frame for ``SFMConfig.object_frame``: x along its crossbar's top edge, from keypoint 0
# to keypoint 1 (120 px apart, whatever the pose).
OBJECT_FRAME_KEYPOINTS = (0, 1)


def shared_data_dir() -> Path:
    """The shared data folder: ``$SFM_SHARED_DATA``, else ``../shared/data`` from the repository root."""
    env = os.environ.get("SFM_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "data"


def default_zarr_path() -> Path:
    return shared_data_dir() / "pusht" / ZARR_NAME


@dataclass
class PushTReplay:
    """The raw arrays of the replay buffer.

    Attributes:
        state: ``(N, 5)`` agent x, y, block x, y, block angle.
        action: ``(N, 2)`` target agent position.
        episode_ends: ``(E,)`` exclusive end index of each episode.
    """

    state: np.ndarray
    action: np.ndarray
    episode_ends: np.ndarray

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    def episode(self, index: int) -> slice:
        """The frames of episode ``index``."""
        if not 0 <= index < self.num_episodes:
            raise IndexError(f"episode {index} out of range: the replay holds {self.num_episodes} episodes")
        start = int(self.episode_ends[index - 1]) if index else 0
        return slice(start, int(self.episode_ends[index]))


def read_pusht_zarr(path: str | Path | None = None) -> PushTReplay:
    """Read the replay zarr at ``path`` (default: the shared copy) into numpy arrays."""
    import zarr

    path = Path(path) if path is not None else default_zarr_path()
    if not path.exists():
        raise FileNotFoundError(
            f"PushT zarr not found at {path}; pass its path or set SFM_SHARED_DATA to the shared data folder"
        )
    root = zarr.open(str(path), mode="r")
    replay = PushTReplay(
        state=np.asarray(root["data/state"][:], dtype=np.float64),
        action=np.asarray(root["data/action"][:], dtype=np.float32),
        episode_ends=np.asarray(root["meta/episode_ends"][:], dtype=np.int64),
    )
    if (
        replay.state.shape[1] != 5
        or replay.action.shape[1] != 2
        or replay.episode_ends[-1] != len(replay.state)
    ):
        raise ValueError(f"{path} does not look like the PushT replay buffer (state (N,5), action (N,2))")
    return replay


class PushTRenderer:
    """Keypoints and frames of PushT states, computed by a gym-pusht environment.

    The pose is applied the way ``reset(options={"reset_to_state": state})`` applies it: from a block at
    angle 0, position before angle (pymunk rotates about the centre of gravity, so the order matters).
    """

    def __init__(self, width: int = 96, height: int = 96) -> None:
        import gym_pusht.envs.pusht as pusht

        self.env = pusht.PushTEnv(
            obs_type="environment_state_agent_pos", observation_width=width, observation_height=height
        )
        self.env.reset(seed=0)

    def set_state(self, state: np.ndarray) -> None:
        env = self.env
        env.agent.position = list(state[:2])
        # a fresh gym-pusht block starts at angle 0; the position setter places the centre of
        # gravity through the current rotation, so start from 0 as ``reset`` does
        env.block.angle = 0.0
        env.block.position = list(state[2:4])
        env.block.angle = float(state[4])
        for shape in (*env.agent.shapes, *env.block.shapes):
            shape.cache_bb()  # refresh the world-space vertices that drawing reads

    def keypoints(self, state: np.ndarray) -> np.ndarray:
        """``(16,)`` float32: the 8 keypoints of the T, ``[x0, y0, x1, y1, ...]``."""
        self.set_state(state)
        return self.env.get_keypoints(self.env._block_shapes).flatten().astype(np.float32)

    def image(self, state: np.ndarray) -> np.ndarray:
        """``(H, W, 3)`` uint8: the observation frame gym-pusht renders for ``state``."""
        self.set_state(state)
        return self.env._render(visualize=False)

    def close(self) -> None:
        self.env.close()


def iter_episode_frames(
    replay: PushTReplay, episode: int, renderer: PushTRenderer, images: bool = False, keypoints: bool = True
) -> Iterator[dict[str, np.ndarray]]:
    """Frames of one episode: ``observation.state`` (2), ``action`` (2), ``observation.environment_state``
    (16) when ``keypoints``, and ``observation.image`` (96, 96, 3) uint8 when ``images``."""
    for i in range(*replay.episode(episode).indices(len(replay.state))):
        state = replay.state[i]
        frame = {"observation.state": state[:2].astype(np.float32), "action": replay.action[i]}
        if keypoints:
            frame["observation.environment_state"] = renderer.keypoints(state)
        if images:
            frame["observation.image"] = renderer.image(state)
        yield frame


def lerobot_features(
    images: bool = False, keypoints: bool = True, size: tuple[int, int] = (96, 96)
) -> dict[str, dict]:
    """The feature spec of the converted dataset, in LeRobotDataset's ``features`` format."""
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": {"axes": ["x", "y"]}},
        "action": {"dtype": "float32", "shape": (2,), "names": {"axes": ["x", "y"]}},
    }
    if keypoints:
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (16,),
            "names": [f"keypoint_{k}_{axis}" for k in range(8) for axis in ("x", "y")],
        }
    if images:
        features["observation.image"] = {
            "dtype": "image",
            "shape": (*size, 3),
            "names": ["height", "width", "channel"],
        }
    return features
