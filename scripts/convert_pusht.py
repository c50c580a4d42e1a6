"""Convert the PushT replay zarr into a local LeRobotDataset v3.

    python scripts/convert_pusht.py --root data/pusht_sfm                 # all 206 episodes, state only
    python scripts/convert_pusht.py --root /tmp/pusht10 --episodes 10      # the first 10 episodes
    python scripts/convert_pusht.py --root data/pusht_img --images         # plus 96x96 frames
    python scripts/convert_pusht.py --root data/pusht_px --images --no-keypoints   # a pixel policy's data

Features: ``observation.state`` (agent x, y), ``observation.environment_state`` (the 8 keypoints of
the T, as gym-pusht's ``environment_state_agent_pos`` observation computes them), ``action`` (target
x, y) and, with ``--images``, ``observation.image`` (the frame gym-pusht renders). 10 fps.
``--no-keypoints`` leaves the keypoints out: a policy trained on them needs them at evaluation, and
``--env.obs_type=pixels_agent_pos`` gives only the image and the agent position.
Train on it with ``lerobot-train --dataset.repo_id=<repo-id> --dataset.root=<root>``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from tqdm import tqdm

from lerobot_sfm.data.pusht import (
    TASK,
    PushTRenderer,
    default_zarr_path,
    iter_episode_frames,
    lerobot_features,
    read_pusht_zarr,
)

FPS = 10


def convert(
    root: Path,
    repo_id: str,
    zarr_path: Path | None = None,
    episodes: int | None = None,
    images: bool = False,
    keypoints: bool = True,
) -> Path:
    """Write the first ``episodes`` episodes (all when None) to a new LeRobotDataset at ``root``."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(
            f"{root} already exists: LeRobotDataset.create needs a new folder; remove it or pick another --root"
        )
    replay = read_pusht_zarr(zarr_path)
    count = replay.num_episodes if episodes is None else episodes
    if not 1 <= count <= replay.num_episodes:
        raise ValueError(f"--episodes must be in 1..{replay.num_episodes}, got {count}")
    dataset = LeRobotDataset.create(
        repo_id,
        fps=FPS,
        features=lerobot_features(images, keypoints),
        root=root,
        robot_type="pusht",
        use_videos=False,
    )
    renderer = PushTRenderer()
    total = int(replay.episode_ends[count - 1])
    with tqdm(total=total, desc=f"converting {count} PushT episodes", unit="frame") as bar:
        for episode in range(count):
            for frame in iter_episode_frames(replay, episode, renderer, images, keypoints):
                dataset.add_frame({**frame, "task": TASK})
                bar.update()
            dataset.save_episode()
    dataset.finalize()
    renderer.close()
    return root


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="new folder to write the dataset to")
    parser.add_argument("--repo-id", default="local/pusht_sfm", help="dataset id stored in its metadata")
    parser.add_argument(
        "--zarr", type=Path, default=None, help=f"replay zarr (default: {default_zarr_path()})"
    )
    parser.add_argument("--episodes", type=int, default=None, help="convert only the first N episodes")
    parser.add_argument("--images", action="store_true", help="also render observation.image (96x96)")
    parser.add_argument(
        "--no-keypoints", action="store_true", help="omit observation.environment_state (for pixel policies)"
    )
    args = parser.parse_args(argv)
    root = convert(args.root, args.repo_id, args.zarr, args.episodes, args.images, not args.no_keypoints)
    print(f"wrote {root}")


if __name__ == "__main__":
    main()
