"""B1's episodes played by the demonstrations themselves: a policy with no model, for scale.

    python scripts/nearest_demo_pusht.py --root data/pusht_sfm --seed 1000   # B1's choice episodes
    python scripts/nearest_demo_pusht.py --root data/pusht_sfm --seed 7      # B1's own episodes

At every replanning the policy looks up the dataset frame whose observation (the agent's position
and the T's 16 keypoints, at the current and the previous step, as sfm's ``n_obs_steps=2`` sees
them; each dimension z-scored over the dataset) is nearest the current one, takes that frame's
demonstrated chunk of ``--chunk`` actions (edge frames repeated past an episode's ends, as LeRobot's
``delta_timestamps`` pad), moves it so that it starts from the agent's current position rather than
the demonstrator's (sfm's ``relative`` action frame), and runs its first ``--n-action-steps``.
``--k`` above 1 runs the distance-weighted mean of the k nearest chunks instead (VINN's rule).

Episodes are gym-pusht's ``PushT-v0`` reset with seeds ``seed, seed + 1, ...``, exactly the ones
``lerobot-eval --seed=<seed>`` plays, up to 300 steps each. Reports ``avg_max_reward`` (each
episode's best reward, averaged, with its standard error), the best episode and ``pc_success`` as
lerobot-eval does, and writes them with every episode's best reward to ``--out/results.json``.
The data source is a LeRobotDataset root or Hub id (``lerobot_sfm.data.lerobot_features``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np
from bench_args import package_versions
from tqdm.auto import tqdm

from lerobot_sfm.data.lerobot_features import load_lerobot_tracks

STATE, KEYPOINTS, ACTION = "observation.state", "observation.environment_state", "action"


def demonstration_bank(source: str, chunk: int) -> dict[str, np.ndarray]:
    """Every frame's observation features ``(N, 36)``, its demonstrated chunk ``(N, chunk, 2)`` and
    its agent position ``(N, 2)``, over all episodes of ``source``."""
    tracks = {name: load_lerobot_tracks(source, name) for name in (STATE, KEYPOINTS, ACTION)}
    features, chunks, states = [], [], []
    for state, keypoints, action in zip(*(t.tracks for t in tracks.values()), strict=True):
        state, keypoints, action = (x.T.numpy().astype(np.float64) for x in (state, keypoints, action))
        steps = np.arange(len(state))
        previous = np.maximum(steps - 1, 0)
        features.append(observation_features(state[previous], state, keypoints[previous], keypoints))
        chunks.append(action[np.minimum(steps[:, None] + np.arange(chunk), len(state) - 1)])
        states.append(state)
    features = np.concatenate(features)
    mean, std = features.mean(0), features.std(0) + 1e-6
    return {
        "features": (features - mean) / std,
        "mean": mean,
        "std": std,
        "chunks": np.concatenate(chunks),
        "states": np.concatenate(states),
    }


def observation_features(state_prev, state, keypoints_prev, keypoints) -> np.ndarray:
    """Two steps of agent position and keypoints side by side, ``(..., 36)``."""
    return np.concatenate([state_prev, state, keypoints_prev, keypoints], -1)


def nearest_chunk(bank: dict[str, np.ndarray], features: np.ndarray, state: np.ndarray, k: int) -> np.ndarray:
    """The demonstrated chunk ``(chunk, 2)`` of the observation nearest ``features`` ``(36,)``, begun at
    ``state``; with ``k > 1`` the mean of the k nearest, weighted by ``exp(-d / (2 d_min))``."""
    distance = (((features - bank["mean"]) / bank["std"] - bank["features"]) ** 2).sum(1)
    nearest = np.argpartition(distance, k - 1)[:k] if k > 1 else distance.argmin()[None]
    weights = np.exp(
        -(distance[nearest] - distance[nearest].min()) / (2 * max(distance[nearest].min(), 1e-9))
    )
    moved = bank["chunks"][nearest] - bank["states"][nearest][:, None] + state
    return (weights[:, None, None] * moved).sum(0) / weights.sum()


def make_env(max_steps: int):
    """gym-pusht's PushT-v0 with B1's observation, ``max_steps`` steps an episode."""
    import gym_pusht  # noqa: F401  (registers PushT-v0)
    import gymnasium as gym

    return gym.make("gym_pusht/PushT-v0", obs_type="environment_state_agent_pos", max_episode_steps=max_steps)


def play(env, bank: dict[str, np.ndarray], seed: int, n_action_steps: int, k: int) -> float:
    """One episode of ``env`` reset from ``seed`` (the reset alone sets the start state), until it
    ends or the env's own step limit truncates it; its best reward."""
    obs, _ = env.reset(seed=seed)
    previous, queue, best = obs, [], 0.0
    while True:
        if not queue:
            features = observation_features(
                previous["agent_pos"],
                obs["agent_pos"],
                previous["environment_state"],
                obs["environment_state"],
            )
            queue = list(nearest_chunk(bank, features, obs["agent_pos"], k)[:n_action_steps])
        previous = obs
        obs, reward, terminated, truncated, _ = env.step(queue.pop(0))
        best = max(best, float(reward))
        if terminated or truncated:
            return best


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="LeRobotDataset root or Hub id (scripts/convert_pusht.py)")
    p.add_argument("--out", type=Path, required=True, help="folder for results.json")
    p.add_argument("--seed", type=int, default=1000, help="first episode's seed (lerobot-eval's --seed)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--chunk", type=int, default=16, help="demonstrated actions per lookup (sfm's chunk_size)")
    p.add_argument("--n-action-steps", type=int, default=8, help="actions run before the next lookup")
    p.add_argument("--k", type=int, default=1, help="nearest observations averaged (1: the nearest's chunk)")
    p.add_argument("--max-steps", type=int, default=300, help="steps per episode (B1: 300)")
    args = p.parse_args(argv)
    package_versions()  # the code and packages this run starts with (read once)
    if not 1 <= args.n_action_steps <= args.chunk or args.k < 1:
        p.error("need 1 <= --n-action-steps <= --chunk and --k >= 1")

    bank = demonstration_bank(args.root, args.chunk)
    seeds = range(args.seed, args.seed + args.episodes)
    env = make_env(args.max_steps)
    best = [play(env, bank, s, args.n_action_steps, args.k) for s in tqdm(seeds, desc="episodes")]
    env.close()
    row = {
        "avg_max_reward": statistics.fmean(best),
        "avg_max_reward_se": statistics.stdev(best) / len(best) ** 0.5 if len(best) > 1 else 0.0,
        "best_episode": max(best),
        "pc_success": 100.0 * sum(b >= 1.0 for b in best) / len(best),
        "max_rewards": best,
    }
    protocol = {**vars(args), "root": str(args.root), "out": str(args.out), "frames": len(bank["features"])}
    protocol["packages"] = package_versions()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps({"protocol": protocol, "row": row}, indent=2) + "\n")
    print(
        f"| nearest demonstration (k={args.k}, n_action_steps={args.n_action_steps}), seed {args.seed} "
        f"| {row['avg_max_reward']:.3f} ± {row['avg_max_reward_se']:.3f} | {row['best_episode']:.3f} "
        f"| {row['pc_success']:.1f} % |"
    )
    return row


if __name__ == "__main__":
    main(sys.argv[1:])
