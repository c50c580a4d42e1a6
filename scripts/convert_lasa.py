"""Convert LASA handwriting demonstrations into a local LeRobotDataset v3.

    python scripts/convert_lasa.py --root data/lasa                       # all 30 shapes, 7 demos each
    python scripts/convert_lasa.py --root /tmp/lasa2 --shapes Angle CShape --downsample 20

One episode per demonstration (7 per shape), task = the shape's name. Each demonstration of ``T``
samples (after keeping every ``--downsample``-th of the 1000 recorded) gives ``T - 1`` frames:
``observation.state`` = the position at step ``t`` (x, y in mm), ``action`` = the position at ``t + 1``.
Stored at ``--fps`` (default 10). Train on it with
``lerobot-train --dataset.repo_id=<repo-id> --dataset.root=<root>``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

FPS = 10


def lasa_features() -> dict:
    return {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    }


def convert(
    root: Path,
    repo_id: str = "local/lasa",
    shapes: list[str] | None = None,
    downsample: int = 10,
    fps: int = FPS,
) -> Path:
    """Write the demonstrations of ``shapes`` (all when None) to a new LeRobotDataset at ``root``."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_sfm.data.lasa import load_lasa

    root = Path(root)
    if root.exists():
        raise FileExistsError(
            f"{root} already exists: LeRobotDataset.create needs a new folder; remove it or pick another --root"
        )
    if downsample < 1:
        raise ValueError(f"--downsample must be >= 1, got {downsample}")
    demos = load_lasa(shapes, downsample=downsample)
    if any(d.shape[-1] < 2 for d in demos.values()):
        raise ValueError(
            f"--downsample {downsample} leaves fewer than 2 samples per demonstration; use a smaller one"
        )
    dataset = LeRobotDataset.create(
        repo_id, fps=fps, features=lasa_features(), root=root, robot_type="lasa_handwriting", use_videos=False
    )
    for name, shape_demos in demos.items():
        for demo in shape_demos:  # (2, T)
            positions = demo.T.numpy()
            for t in range(len(positions) - 1):
                dataset.add_frame(
                    {"observation.state": positions[t], "action": positions[t + 1], "task": name}
                )
            dataset.save_episode()
    dataset.finalize()
    return root


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="new folder to write the dataset to")
    parser.add_argument("--repo-id", default="local/lasa", help="dataset id stored in its metadata")
    parser.add_argument("--shapes", nargs="+", default=None, help="LASA shape names (default: all 30)")
    parser.add_argument("--downsample", type=int, default=10, help="keep every N-th sample (1000 recorded)")
    parser.add_argument("--fps", type=int, default=FPS, help="frame rate stored in the dataset")
    args = parser.parse_args(argv)
    root = convert(args.root, args.repo_id, args.shapes, args.downsample, args.fps)
    print(f"wrote {root}")


if __name__ == "__main__":
    main()
