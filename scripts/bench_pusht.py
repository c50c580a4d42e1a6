"""Benchmark B1 (docs/BENCHMARKS.md): sfm, diffusion and act on PushT, closed loop, in one script.

    python scripts/bench_pusht.py --out runs/b1                 # the full protocol (hours on 2 cores)
    python scripts/bench_pusht.py --out runs/b1 --policies sfm  # iterate on sfm alone, same protocol
    python scripts/bench_pusht.py --out /tmp/b1smoke --smoke    # a minute: 2 steps, 1 short episode, tiny models

For each policy: ``lerobot-train`` with the B1 flags (``--steps=3000 --batch_size=64 --seed=1000
--num_workers=0 --policy.device=cpu``, ``--train-seed`` for another seed; diffusion and act with
the B1 overrides, sfm with the policy section of ``configs/pusht_sfm.json``), timed on the wall
clock (process start included); then ``lerobot-eval --env.type=pusht
--env.obs_type=environment_state_agent_pos --eval.n_episodes=50 --eval.batch_size=10
--eval.use_async_envs=false --seed=7``; then, in this process with
``torch.set_num_threads(1)``, each trained policy is loaded with its processors and timed on the same
preprocessed dataset observations (batch 1): ``predict_action_chunk`` per call, and ``select_action``
amortised over ``--latency-calls`` consecutive calls (chunk predictions included, processors excluded).
Prints a Markdown table (each ``avg_max_reward`` with its standard error over the episodes, and the best
episode's) and writes ``results.json`` and ``results.md`` under ``--out``; logs go to
``--out/<policy>/{train,eval}.log``. ``--smoke`` numbers say nothing about the methods.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench_args import package_versions

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
POLICIES = ("sfm", "diffusion", "act")
SFM_CONFIG = REPO / "configs" / "pusht_sfm.json"

TRAIN_FLAGS = ["--batch_size=64", "--num_workers=0", "--policy.device=cpu"]
TRAIN_SEED = 1000  # B1's; --train-seed trains another to measure the spread across trainings
POLICY_FLAGS = {
    "diffusion": [
        "--policy.down_dims=[128,256,512]",
        "--policy.horizon=16",
        "--policy.n_action_steps=8",
        "--policy.n_obs_steps=2",
        "--policy.drop_n_last_frames=7",
        "--policy.num_inference_steps=10",
    ],
    "act": ["--policy.chunk_size=16", "--policy.n_action_steps=8"],
}
# --smoke only: models small enough to train and evaluate in seconds (not the B1 models)
SMOKE_FLAGS = {
    "sfm": [
        "--policy.num_atoms=8",
        "--policy.max_atom_len=4",
        "--policy.dim=32",
        "--policy.depth=1",
        "--policy.heads=2",
        "--policy.context_hidden=32",
        "--policy.chunk_size=8",
        "--policy.n_action_steps=4",
        "--policy.sample_steps=2",
    ],
    "diffusion": [
        "--policy.down_dims=[16,32,64]",
        "--policy.horizon=16",
        "--policy.n_action_steps=8",
        "--policy.n_obs_steps=2",
        "--policy.drop_n_last_frames=7",
        "--policy.num_inference_steps=2",
        "--policy.diffusion_step_embed_dim=16",
    ],
    "act": [
        "--policy.chunk_size=8",
        "--policy.n_action_steps=4",
        "--policy.dim_model=32",
        "--policy.n_heads=2",
        "--policy.dim_feedforward=64",
        "--policy.n_encoder_layers=1",
        "--policy.n_decoder_layers=1",
        "--policy.use_vae=false",
    ],
}
EVAL_FLAGS = [
    "--env.type=pusht",
    "--env.obs_type=environment_state_agent_pos",
    "--eval.use_async_envs=false",
    "--seed=7",
    "--policy.device=cpu",
]


def sfm_flags(config_path: Path = SFM_CONFIG) -> list[str]:
    """``--policy.<k>=<v>`` for the policy section of configs/pusht_sfm.json (type and device set here)."""
    try:
        policy = json.loads(Path(config_path).read_text())["policy"]
    except (OSError, json.JSONDecodeError, KeyError) as err:
        raise SystemExit(
            f"cannot read the 'policy' section of {config_path} ({err}); pass --sfm-config"
        ) from err
    flags = []
    for key, value in policy.items():
        if key in ("type", "device", "push_to_hub"):
            continue
        text = (
            str(value).lower()
            if isinstance(value, bool)
            else json.dumps(value)
            if isinstance(value, list)
            else value
        )
        flags.append(f"--policy.{key}={text}")
    return flags


def check_requirements(policies: list[str]) -> None:
    """Fail before any training when a policy's optional dependency is missing."""
    import importlib.util

    needs = {"diffusion": ("diffusers", "lerobot[diffusion]")}
    missing = [
        (p, *needs[p]) for p in policies if p in needs and importlib.util.find_spec(needs[p][0]) is None
    ]
    if missing:
        lines = [f"  {p}: needs the '{mod}' package: pip install '{extra}'" for p, mod, extra in missing]
        raise SystemExit(
            "missing dependencies (nothing was trained):\n"
            + "\n".join(lines)
            + f"\nInstall them into {sys.prefix}, or leave those policies out with --policies"
        )


THREADS: int | None = None  # --threads: torch/OpenMP threads of every lerobot-train and lerobot-eval


def hf_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("WANDB_MODE", "disabled")
    if THREADS is not None:  # torch sizes its intra-op pool from these at start-up
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(THREADS)
    return env


def run(cmd: list[str], log: Path, timeout: float | None, append: bool = False) -> float:
    """Run ``cmd`` with output to ``log``; returns wall seconds; on failure raises with the log's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with log.open("a" if append else "w") as f:
        f.write(" ".join(cmd) + "\n\n")
        f.flush()
        proc = subprocess.run(
            cmd, stdout=f, stderr=subprocess.STDOUT, env=hf_env(), cwd=REPO, timeout=timeout
        )
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        tail = log.read_text()[-3000:]
        raise RuntimeError(f"{cmd[0]} failed (exit {proc.returncode}); full log in {log}:\n{tail}")
    return seconds


def ensure_dataset(root: Path, repo_id: str, episodes: int | None) -> Path:
    if (root / "meta" / "info.json").is_file():
        return root
    if root.exists():
        raise SystemExit(
            f"{root} exists but holds no LeRobotDataset (meta/info.json); remove it or fix --dataset-root"
        )
    cmd = [
        sys.executable,
        str(REPO / "scripts" / "convert_pusht.py"),
        "--root",
        str(root),
        "--repo-id",
        repo_id,
    ]
    if episodes is not None:
        cmd += ["--episodes", str(episodes)]
    print(f"converting PushT into {root} ...", flush=True)
    run(cmd, root.parent / f"{root.name}_convert.log", timeout=None)
    return root


def checkpoint_step(checkpoint: Path) -> int:
    """The training step a LeRobot checkpoint folder (``checkpoints/<step>`` or ``last``) was saved at."""
    return int(json.loads((checkpoint / "training_state" / "training_step.json").read_text())["step"])


def close_interrupted_segment(segments: list[dict], last: Path) -> None:
    """Give the segment a killed run left open the time it spent up to its last checkpoint.

    Steps after that checkpoint are trained again by the resumed run, so they do not count.
    """
    open_segment = segments[-1] if segments and "seconds" not in segments[-1] else None
    if open_segment is None:
        return
    saved = last / "training_state" / "training_step.json"
    useful = checkpoint_step(last) > open_segment["start_step"]
    open_segment["seconds"] = max(0.0, saved.stat().st_mtime - open_segment["started"]) if useful else 0.0
    open_segment["interrupted"] = True


def train(policy: str, args, out: Path) -> tuple[Path, dict]:
    """``lerobot-train`` one policy; returns (pretrained_model dir, its record: wall seconds, threads).

    Checkpoints are saved every ``--save-freq`` steps; with ``--reuse``, a run that was killed (a
    session that ended, a machine that went away) resumes from its last checkpoint with LeRobot's
    ``--resume=true``, and its training time is the sum of its segments, each counted up to the
    last checkpoint it wrote (``train_segments.json``).
    """
    train_dir = out / policy / "train"
    record = out / policy / "train_time.json"
    segments_path = out / policy / "train_segments.json"
    last = train_dir / "checkpoints" / "last"
    ckpt = last / "pretrained_model"
    if args.reuse and ckpt.is_dir() and record.is_file():
        done = json.loads(record.read_text())
        print(f"[{policy}] reusing {ckpt} (trained in {done['train_time_s']:.0f} s)", flush=True)
        return ckpt, {"train_time_s": done["train_time_s"], "train_threads": done.get("threads", "unknown")}
    resume = args.reuse and ckpt.is_dir() and segments_path.is_file()
    if train_dir.exists() and not resume:
        if not args.overwrite:
            raise SystemExit(
                f"{train_dir} exists: pass --reuse to keep its finished checkpoint (or resume an "
                f"interrupted run) or --overwrite to retrain"
            )
        shutil.rmtree(train_dir)
    segments = json.loads(segments_path.read_text()) if resume else []
    if resume:
        close_interrupted_segment(segments, last)
        step = checkpoint_step(last)
        cmd = [str(BIN / "lerobot-train"), f"--config_path={ckpt / 'train_config.json'}", "--resume=true"]
        print(f"[{policy}] resuming at step {step} of {args.steps} from {last.resolve()} ...", flush=True)
    else:
        step = 0
        flags = sfm_flags(args.sfm_config) if policy == "sfm" else list(POLICY_FLAGS[policy])
        if args.smoke:
            flags += SMOKE_FLAGS[policy]
        cmd = [
            str(BIN / "lerobot-train"),
            f"--policy.type={policy}",
            f"--dataset.repo_id={args.repo_id}",
            f"--dataset.root={args.dataset_root}",
            f"--steps={args.steps}",
            *TRAIN_FLAGS,
            f"--seed={args.train_seed}",
            *flags,
            f"--save_freq={min(args.save_freq, args.steps)}",
            f"--log_freq={max(1, min(200, args.steps))}",
            f"--output_dir={train_dir}",
            f"--job_name=b1_{policy}",
            "--policy.push_to_hub=false",
            "--wandb.enable=false",
        ]
        if args.smoke:
            cmd = [c for c in cmd if c != "--batch_size=64"] + ["--batch_size=8"]
        print(f"[{policy}] training {args.steps} steps ...", flush=True)
    segments.append({"start_step": step, "started": time.time(), "threads": THREADS or "all cores"})
    segments_path.parent.mkdir(parents=True, exist_ok=True)
    segments_path.write_text(json.dumps(segments, indent=1))
    segments[-1]["seconds"] = run(cmd, out / policy / "train.log", timeout=None, append=resume)
    segments_path.write_text(json.dumps(segments, indent=1))
    if not ckpt.is_dir() or checkpoint_step(last) != args.steps:
        raise RuntimeError(
            f"[{policy}] lerobot-train finished but {ckpt} is missing or not at step {args.steps}; "
            f"see {out / policy / 'train.log'}"
        )
    seconds = sum(seg["seconds"] for seg in segments)
    # the thread count goes with the time: a run reused from another day may have used other threads
    used = sorted({str(seg["threads"]) for seg in segments})
    threads = used[0] if len(used) == 1 else "/".join(used)
    record.write_text(
        json.dumps(
            {"train_time_s": seconds, "steps": args.steps, "threads": threads, "segments": len(segments)}
        )
    )
    print(f"[{policy}] trained in {seconds:.0f} s ({len(segments)} segment(s))", flush=True)
    return ckpt, {"train_time_s": seconds, "train_threads": threads}


def evaluate(policy: str, ckpt: Path, args, out: Path) -> dict:
    eval_dir = out / policy / "eval"
    info_path = eval_dir / "eval_info.json"
    if args.reuse and info_path.is_file():
        overall = json.loads(info_path.read_text())["overall"]
        # a policy retrained after its evaluation, or a different episode count, is evaluated again
        newer = info_path.stat().st_mtime > (ckpt / "model.safetensors").stat().st_mtime
        if newer and int(overall["n_episodes"]) == args.episodes:
            print(f"[{policy}] reusing the evaluation in {info_path}", flush=True)
            return eval_row(info_path, float(overall["eval_s"]))
    if eval_dir.exists():
        shutil.rmtree(eval_dir)
    batch = min(10, args.episodes)
    cmd = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={ckpt}",
        *EVAL_FLAGS,
        f"--eval.n_episodes={args.episodes}",
        f"--eval.batch_size={batch}",
        f"--output_dir={eval_dir}",
    ]
    if args.episode_length is not None:
        cmd.append(f"--env.episode_length={args.episode_length}")
    print(f"[{policy}] evaluating {args.episodes} episodes ...", flush=True)
    seconds = run(cmd, out / policy / "eval.log", timeout=None)
    if not info_path.is_file():
        raise RuntimeError(f"[{policy}] lerobot-eval wrote no {info_path}; see {out / policy / 'eval.log'}")
    return eval_row(info_path, seconds)


def eval_row(info_path: Path, seconds: float | None = None) -> dict:
    """One lerobot-eval output's columns: mean best reward, its standard error, best episode, success."""
    info = json.loads(info_path.read_text())
    overall = info["overall"]
    best = [float(r) for task in info["per_task"] for r in task["metrics"]["max_rewards"]]
    return {
        "avg_max_reward": float(overall["avg_max_reward"]),
        # One evaluation's own spread: retraining the same config moved B1's 50-episode mean by 0.07,
        # so a table that compares means shows how settled each one is, and how close any episode came.
        "avg_max_reward_se": statistics.stdev(best) / math.sqrt(len(best)) if len(best) > 1 else None,
        "best_episode_max_reward": max(best),
        "pc_success": float(overall["pc_success"]),
        "n_episodes": int(overall["n_episodes"]),
        "eval_time_s": seconds,
        "eval_info": str(info_path),
    }


def observations(dataset_root: Path, repo_id: str, count: int) -> list[dict]:
    """The first ``count`` frames' raw observations (batch 1): the same inputs for every policy."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=dataset_root)
    keys = ("observation.state", "observation.environment_state")
    frames = []
    for i in range(min(count, len(ds))):
        item = ds[i]
        frames.append({k: item[k][None].to(torch.float32) for k in keys})
    return frames


def latency(ckpt: Path, frames: list[dict], calls: int, warmup: int = 3) -> dict:
    """ms per ``predict_action_chunk`` and amortised ms per ``select_action`` (1 thread, batch 1)."""
    import lerobot_policy_sfm  # noqa: F401  (registers 'sfm')
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    torch.set_num_threads(1)
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(ckpt, config=cfg)
    policy.eval()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    batches = [pre(dict(f)) for f in frames]
    with torch.inference_mode():
        torch.manual_seed(0)
        policy.reset()
        policy.select_action(batches[0])  # fills the observation queues
        for _ in range(warmup):
            policy.predict_action_chunk(batches[0])
        start = time.perf_counter()
        for i in range(calls):
            policy.predict_action_chunk(batches[i % len(batches)])
        chunk_ms = (time.perf_counter() - start) / calls * 1e3

        policy.reset()
        for i in range(warmup):
            policy.select_action(batches[i % len(batches)])
        policy.reset()
        start = time.perf_counter()
        for i in range(calls):
            policy.select_action(batches[i % len(batches)])
        select_ms = (time.perf_counter() - start) / calls * 1e3
    params = sum(p.numel() for p in policy.parameters())
    return {"predict_action_chunk_ms": chunk_ms, "select_action_ms": select_ms, "n_params": params}


def duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def reward_cells(row: dict) -> str:
    """``mean ± s.e. | best episode`` of an :func:`eval_row` (no s.e. for one episode)."""
    se = "" if row["avg_max_reward_se"] is None else f" ± {row['avg_max_reward_se']:.3f}"
    return f"{row['avg_max_reward']:.3f}{se} | {row['best_episode_max_reward']:.3f}"


def table(rows: list[dict]) -> str:
    base = next((r for r in rows if r["policy"] == "diffusion"), None)
    lines = [
        "| policy | avg_max_reward (± s.e.) | best episode | pc_success | train time (threads) "
        "| predict_action_chunk ms | select_action ms | ratio to diffusion |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = (
            f"{r['select_action_ms'] / base['select_action_ms']:.2f}x" if base else "n/a (diffusion not run)"
        )
        threads = r.get("train_threads", "unknown")
        lines.append(
            f"| {r['policy']} | {reward_cells(r)} | {r['pc_success']:.1f} % "
            f"| {duration(r['train_time_s'])} ({threads}) "
            f"| {r['predict_action_chunk_ms']:.2f} | {r['select_action_ms']:.2f} | {ratio} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--dataset-root",
        type=Path,
        default=REPO / "data" / "pusht_sfm",
        help="converted PushT LeRobotDataset (converted with scripts/convert_pusht.py if missing)",
    )
    parser.add_argument("--repo-id", default="local/pusht_sfm", help="the dataset's repo id")
    parser.add_argument(
        "--out", type=Path, required=True, help="folder for runs, logs, results.json, results.md"
    )
    parser.add_argument("--steps", type=int, default=None, help="training steps (B1: 3000)")
    parser.add_argument("--episodes", type=int, default=None, help="evaluation episodes (B1: 50)")
    parser.add_argument(
        "--episode-length", type=int, default=None, help="env steps per episode (default: gym-pusht's 300)"
    )
    parser.add_argument(
        "--train-seed",
        type=int,
        default=TRAIN_SEED,
        help=f"lerobot-train's --seed (B1: {TRAIN_SEED}; others show the spread across trainings)",
    )
    parser.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES))
    parser.add_argument(
        "--latency-calls", type=int, default=None, help="calls timed per latency figure (default 100)"
    )
    parser.add_argument(
        "--sfm-config", type=Path, default=SFM_CONFIG, help="JSON whose 'policy' section sets sfm's flags"
    )
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="tiny run to check the pipeline: 2 steps, 1 episode of 10 steps, tiny models",
    )
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="keep finished training runs and evaluations under --out (times from their records); "
        "a policy retrained since its evaluation is evaluated again",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="delete and redo existing training runs under --out"
    )
    parser.add_argument(
        "--save-freq",
        type=int,
        default=1000,
        help="checkpoint every n training steps, so that --reuse can resume a killed run (default 1000)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads of each training and evaluation (default: torch's own, all cores); "
        "1 lets two policies train side by side on a 2-core machine without slowing each other",
    )
    args = parser.parse_args(argv)
    package_versions()  # the code and packages this run starts with (read once)
    global THREADS
    THREADS = args.threads
    if args.smoke:
        args.steps = args.steps or 2
        args.episodes = args.episodes or 1
        args.episode_length = args.episode_length or 10
        args.latency_calls = args.latency_calls or 10
    args.steps = args.steps or 3000
    args.episodes = args.episodes or 50
    args.latency_calls = args.latency_calls or 100
    check_requirements(args.policies)
    args.out.mkdir(parents=True, exist_ok=True)
    ensure_dataset(args.dataset_root, args.repo_id, 2 if args.smoke else None)

    frames = observations(args.dataset_root, args.repo_id, 64)
    rows = []
    for policy in args.policies:
        ckpt, trained = train(policy, args, args.out)
        row = {"policy": policy, **trained, "checkpoint": str(ckpt)}
        row |= evaluate(policy, ckpt, args, args.out)
        row |= latency(ckpt, frames, args.latency_calls)
        rows.append(row)
        print(
            f"[{policy}] {json.dumps({k: v for k, v in row.items() if isinstance(v, float | int)})}",
            flush=True,
        )

    md = table(rows)
    protocol = {
        "benchmark": "B1",
        "smoke": args.smoke,
        "steps": args.steps,
        "eval_episodes": args.episodes,
        "episode_length": args.episode_length,
        "dataset_root": str(args.dataset_root),
        "train_flags": [*TRAIN_FLAGS, f"--seed={args.train_seed}"],
        "policy_flags": {
            p: (sfm_flags(args.sfm_config) if p == "sfm" else POLICY_FLAGS[p]) for p in args.policies
        },
        "smoke_flags": {p: SMOKE_FLAGS[p] for p in args.policies} if args.smoke else None,
        "eval_flags": EVAL_FLAGS,
        "latency": {
            "threads": 1,
            "batch": 1,
            "calls": args.latency_calls,
            "inputs": "first 64 dataset frames",
        },
        "train_time": "wall clock of lerobot-train, process start included",
        "threads": args.threads or "torch default",
        "packages": package_versions(),
    }
    result = {"protocol": protocol, "results": rows, "table": md}
    (args.out / "results.json").write_text(json.dumps(result, indent=2))
    (args.out / "results.md").write_text(md + "\n")
    print(md)
    if args.smoke:
        print("(smoke run: tiny models, 2 steps; these numbers say nothing about the methods)")
    return result


if __name__ == "__main__":
    main()
