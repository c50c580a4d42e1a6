"""Evaluate a trained SFM checkpoint on PushT through TorchRL (Collector, MultiStepActorWrapper).

    python scripts/eval_torchrl.py --policy-path outputs/train/checkpoints/last/pretrained_model --episodes 50

Prints the success rate (gym-pusht's is_success: coverage > 0.95) and the mean max reward
(coverage / 0.95, clipped to 1) over the episodes, with zero flow noise (ExplorationType.DETERMINISTIC).
Seeds follow lerobot-eval's (``--seed`` + episode index for batch size ``--batch-size``), so the
two evaluations start from the same states.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=1, help="parallel envs (a SerialEnv)")
    parser.add_argument("--episode-length", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1000, help="lerobot-eval's default seed")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--output", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    from lerobot_policy_sfm.torchrl_sfm import SFMActor, load_sfm

    from lerobot_sfm.rl import chunked_actor, evaluate, make_pusht_env

    policy, pre, post = load_sfm(args.policy_path, args.device)
    cfg = policy.config
    env = make_pusht_env(args.batch_size, cfg.n_obs_steps, args.episode_length, seed=args.seed)
    actor = chunked_actor(SFMActor(policy, pre, post), cfg.chunk_size, cfg.n_action_steps)
    result = evaluate(env, actor, args.episodes, args.episode_length)  # closes env
    print(f"episodes: {result['n_episodes']}")
    print(f"success: {result['pc_success']:.1f}%")
    print(f"avg max reward (coverage): {result['avg_max_reward']:.4f}")
    if args.output is not None:
        args.output.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
