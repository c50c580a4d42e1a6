"""Evaluate a trained SFM checkpoint on PushT through TorchRL (Collector, MultiStepActorWrapper).

    python scripts/eval_torchrl.py --policy-path outputs/train/checkpoints/last/pretrained_model --episodes 50
    # the same episodes as a lerobot-eval run (its --seed and --eval.batch_size), compared episode by episode
    python scripts/eval_torchrl.py --policy-path <checkpoint> --episodes 50 --batch-size 10 --seed 7 \
        --noise random --compare <lerobot-eval output_dir>/eval_info.json

Prints the success rate (gym-pusht's is_success: coverage > 0.95) and the mean max reward
(coverage / 0.95, clipped to 1) over the episodes, with zero flow noise (``--noise zero``,
ExplorationType.DETERMINISTIC) or fresh noise every chunk (``--noise random``, as lerobot-eval
draws it). Seeds follow lerobot-eval's (``--seed`` + episode index for batch size
``--batch-size``), so the two evaluations start from the same states; ``--compare`` reads a
lerobot-eval ``eval_info.json`` of the same episodes and prints the paired difference of max
reward with its standard error (within sampling noise: at most two standard errors).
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
    parser.add_argument("--noise", choices=["zero", "random"], default="zero", help="the flow's source noise")
    parser.add_argument("--compare", type=Path, help="a lerobot-eval eval_info.json of the same episodes")
    parser.add_argument("--output", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args(argv)
    theirs = read_lerobot_eval(args.compare, args.episodes) if args.compare else None
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    from lerobot_policy_sfm.torchrl_sfm import SFMActor, load_sfm

    from lerobot_sfm.rl import chunked_actor, evaluate, make_pusht_env

    policy, pre, post = load_sfm(args.policy_path, args.device)
    cfg = policy.config
    env = make_pusht_env(args.batch_size, cfg.n_obs_steps, args.episode_length, seed=args.seed)
    actor = chunked_actor(SFMActor(policy, pre, post), cfg.chunk_size, cfg.n_action_steps)
    result = evaluate(env, actor, args.episodes, args.episode_length, deterministic=args.noise == "zero")
    result["noise"] = args.noise
    print(f"episodes: {result['n_episodes']} (flow noise: {args.noise})")
    print(f"success: {result['pc_success']:.1f}%")
    print(f"avg max reward (coverage): {result['avg_max_reward']:.4f}")
    if theirs is not None:
        result["compared_with"] = {"path": str(args.compare), **paired_difference(result, theirs)}
        c = result["compared_with"]
        print(
            f"lerobot-eval: success {c['their_pc_success']:.1f}%, avg max reward {c['their_avg_max_reward']:.4f}; "
            f"TorchRL - lerobot-eval per episode: {c['mean_difference']:+.4f} +- {c['standard_error']:.4f} (s.e.)"
            f" -> {'within' if c['within_noise'] else 'OUTSIDE'} sampling noise (2 s.e.)"
        )
    if args.output is not None:
        args.output.write_text(json.dumps(result, indent=2))
    return result


def read_lerobot_eval(path: Path, episodes: int) -> dict:
    """Per-episode max rewards and successes of a lerobot-eval ``eval_info.json`` (its episode order)."""
    try:
        tasks = json.loads(Path(path).read_text())["per_task"]
        max_rewards = [r for t in tasks for r in t["metrics"]["max_rewards"]]
        successes = [bool(s) for t in tasks for s in t["metrics"]["successes"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(
            f"--compare {path}: not a lerobot-eval eval_info.json with per-task metrics ({e!r})"
        ) from e
    if len(max_rewards) != episodes:
        raise SystemExit(
            f"--compare {path} holds {len(max_rewards)} episodes; run with --episodes {len(max_rewards)}"
        )
    return {"max_rewards": max_rewards, "successes": successes}


def paired_difference(ours: dict, theirs: dict) -> dict:
    """Mean and standard error of the per-episode difference of max reward (same start states)."""
    diffs = [a - b for a, b in zip(ours["max_rewards"], theirs["max_rewards"], strict=True)]
    n = len(diffs)
    mean = sum(diffs) / n
    se = (sum((d - mean) ** 2 for d in diffs) / (n - 1) / n) ** 0.5 if n > 1 else float("inf")
    return {
        "their_pc_success": 100.0 * sum(theirs["successes"]) / n,
        "their_avg_max_reward": sum(theirs["max_rewards"]) / n,
        "mean_difference": mean,
        "standard_error": se,
        "within_noise": abs(mean) <= 2 * se,
    }


if __name__ == "__main__":
    main()
