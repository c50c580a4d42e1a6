"""How far ahead of the agent an SFM checkpoint's actions lie in gym-pusht, against the demonstrations.

    python scripts/action_gaps.py --policy-path runs/b1_cfg/sfm/train/checkpoints/last/pretrained_model \
        --root data/pusht_sfm --episodes 5 --set chunk_candidates=8,chunk_select=coherent

PushT's action is the target the agent is pulled towards, so ``|action - agent position|`` is how
hard the agent is driven, ``|a_t - a_{t-1}|`` how far the target moves in one step, and the T's move
(its 8 keypoints' mean displacement, ``observation.environment_state``) how much it pushes. Printed in
the workspace's pixels (of 512), as mean / median / 90th percentile, for the demonstrations of a
LeRobotDataset (local root or Hub id) and for the policy rolled out in gym-pusht
(``obs_type=environment_state_agent_pos``, episodes seeded ``--seed + i``), once with the
checkpoint's inference settings and once per ``--set`` (comma-separated ``field=value`` of the
``SFMConfig`` fields the policy reads at every chunk, ``bench_args.INFERENCE_FIELDS``). The policy's
step-to-step moves are split into those inside a chunk and those where a new chunk starts (every
``n_action_steps`` steps): a chunk that begins far from where the previous one was heading shows
up in the second.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

from bench_args import parse_settings


def spread(values) -> dict:
    """Mean, median and 90th percentile of a list of distances, and how many there are."""
    import numpy as np

    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p90": float("nan"), "count": 0}
    return {
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p90": float(np.percentile(v, 90)),
        "count": int(v.size),
    }


def demonstration_gaps(repo_id: str, root: Path | None) -> dict:
    """The demonstrations' ``|action - state|``, ``|a_t - a_{t-1}|`` and the T's move (within
    episodes), pixels."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    keys = ["action", "observation.state", "observation.environment_state", "episode_index"]
    missing = [k for k in keys if k not in ds.features]
    if missing:
        raise SystemExit(
            f"{repo_id} lacks {missing}: this diagnostic reads PushT's state, keypoints and actions "
            "(convert the PushT zarr with scripts/convert_pusht.py, or pass --root to such a dataset)"
        )
    columns = ds.hf_dataset.select_columns(keys)
    action, state, keypoints = (np.asarray(columns[k], dtype=float) for k in keys[:3])
    episode = np.asarray(columns["episode_index"])
    same_episode = episode[1:] == episode[:-1]
    moves = np.linalg.norm(np.diff(action, axis=0), axis=1)[same_episode]
    return {
        "ahead": spread(np.linalg.norm(action - state, axis=1)),
        "within": spread(moves),
        "new_chunk": None,
        "block": spread(block_moves(keypoints[:-1], keypoints[1:])[same_episode]),
    }


def block_moves(before, after):
    """``(N,)``: the T's move, its keypoints' mean displacement, between ``(N, 16)`` keypoint rows."""
    import numpy as np

    before, after = (np.asarray(k, dtype=float).reshape(len(k), -1, 2) for k in (before, after))
    return np.linalg.norm(after - before, axis=-1).mean(-1)


def rollout_gaps(policy, pre, post, episodes: int, seed: int, episode_length: int) -> dict:
    """The policy's ``|action - agent position|``, target moves and the T's move in gym-pusht, pixels."""
    import gym_pusht  # noqa: F401  (registers the environment)
    import gymnasium as gym
    import numpy as np
    import torch

    env = gym.make(
        "gym_pusht/PushT-v0", obs_type="environment_state_agent_pos", max_episode_steps=episode_length
    )
    every = policy.config.n_action_steps
    ahead, within, new_chunk, block = [], [], [], []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            policy.reset()
            previous = None
            for t in range(episode_length):
                batch = {
                    "observation.state": torch.as_tensor(obs["agent_pos"], dtype=torch.float32)[None],
                    "observation.environment_state": torch.as_tensor(
                        obs["environment_state"], dtype=torch.float32
                    )[None],
                }
                with torch.no_grad():
                    action = post(policy.select_action(pre(batch)))[0].numpy().astype(float)
                ahead.append(float(np.linalg.norm(action - obs["agent_pos"])))
                if previous is not None:
                    (new_chunk if t % every == 0 else within).append(float(np.linalg.norm(action - previous)))
                previous = action
                keypoints = obs["environment_state"]
                obs, _, terminated, truncated, _ = env.step(action)
                block.append(float(block_moves([keypoints], [obs["environment_state"]])[0]))
                if terminated or truncated:
                    break
    finally:
        env.close()
    return {
        "ahead": spread(ahead),
        "within": spread(within),
        "new_chunk": spread(new_chunk),
        "block": spread(block),
    }


COLUMNS = {
    "ahead": "action - agent (px)",
    "within": "target's move inside a chunk (px)",
    "new_chunk": "target's move where a chunk starts (px)",
    "block": "T's move (px)",
}


def table(rows: list[dict]) -> str:
    def cell(s):
        return "-" if s is None else f"{s['mean']:.1f} / {s['median']:.1f} / {s['p90']:.1f}"

    lines = [
        "| actions | " + " | ".join(COLUMNS.values()) + " |",
        "|---|" + "---|" * len(COLUMNS),
    ]
    lines += ["| " + " | ".join([r["actions"], *(cell(r[k]) for k in COLUMNS)]) + " |" for r in rows]
    return "\n".join(lines) + "\n(mean / median / 90th percentile)"


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument(
        "--root", type=Path, default=None, help="LeRobotDataset root (default: the Hub cache)"
    )
    parser.add_argument("--repo-id", default="local/pusht_sfm")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--episode-length", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1000, help="lerobot-eval's default seed")
    parser.add_argument("--set", dest="settings", type=parse_settings, action="append", default=[])
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch
    from lerobot_policy_sfm.torchrl_sfm import load_sfm

    torch.manual_seed(args.seed)
    rows = [{"actions": "demonstrations", **demonstration_gaps(args.repo_id, args.root)}]
    for settings in [{}, *args.settings]:
        policy, pre, post = load_sfm(args.policy_path, "cpu")
        if settings:
            policy.config = dataclasses.replace(policy.config, **settings)  # checked as a config is
        gaps = rollout_gaps(policy, pre, post, args.episodes, args.seed, args.episode_length)
        label = ", ".join(f"{k}={v}" for k, v in settings.items()) or "checkpoint's settings"
        rows.append({"actions": f"policy ({label})", **gaps})
    print(table(rows))
    return rows


if __name__ == "__main__":
    main()
