"""Benchmark B7 (docs/BENCHMARKS.md): where time goes, sfm against diffusion and act, in one run.

    python scripts/bench_speed.py --b1 runs/b1 --out runs/b7                      # after bench_pusht.py
    python scripts/bench_speed.py --b1 runs/b1 --out runs/b7 --eval-episodes 50   # + closed loop per ODE step count
    python scripts/bench_speed.py --b1 /tmp/b1smoke --out /tmp/b7 --smoke          # seconds, after a B1 --smoke

All in this process, one thread by default (``--threads``), on the B1 checkpoints under ``--b1``
(``<policy>/train/checkpoints/last/pretrained_model``) and the same PushT dataset:

1. **Inference latency** of every policy found: ``predict_action_chunk`` per call and
   ``select_action`` amortised over consecutive calls, batch 1, processors excluded (the same
   function as B1's table).
2. **ODE steps** of sfm (1, 2, 4, 10 Euler steps; one Euler step is the endpoint prediction
   ``R_flow`` at ``t = 0`` that the joint loss trains): latency, its ratio to one forward pass of the
   velocity network (both under ``no_grad``, timed in alternating rounds, the median of the
   per-round ratios, so that load on a shared machine cancels), and the accuracy each gives on the
   first ``--accuracy-frames`` dataset frames:
   the mean L2 distance (normalized action units) of the chunk to the recorded chunk, and to the
   10-step chunk from the same noise. ``--eval-episodes N`` also runs lerobot-eval (B1's flags) at
   each step count for pc_success / avg_max_reward.
3. **Training throughput**: samples per second of the policy update (forward, backward, AdamW step,
   each policy's own optimizer preset) on the same real batches for sfm, diffusion and act
   (data loading excluded and reported on its own: it is LeRobot's and the same for all), and a
   torch.profiler table of where sfm's step goes (self CPU time by operator).

Writes ``results.json`` and ``results.md`` under ``--out``. The geometry-term table of B7 comes from
``scripts/bench_geometry.py``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_pusht  # noqa: E402  (B1's latency function, flags and dataset defaults)
from bench_args import package_versions  # noqa: E402

STEP_COUNTS = (1, 2, 4, 10)


def checkpoint(b1: Path, policy: str) -> Path:
    return b1 / policy / "train" / "checkpoints" / "last" / "pretrained_model"


def load(ckpt: Path):
    """A trained policy and its preprocessor, on the CPU, in eval mode."""
    import lerobot_policy_sfm  # noqa: F401  (registers 'sfm')
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(ckpt, config=cfg)
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    return policy.eval(), pre, cfg


def timed(fn, calls: int, warmup: int = 3) -> float:
    """Milliseconds per call of ``fn()``."""
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e3


def timed_pair(a, b, calls: int, rounds: int = 5) -> tuple[float, float, float]:
    """ms per call of ``a()`` and of ``b()``, and the median over ``rounds`` of their per-round ratio.

    The two are timed in alternating rounds, so a load that comes and goes on a shared machine
    slows both sides of the ratio alike; the medians drop the rounds it hit hardest.
    """
    a_ms, b_ms = [], []
    for _ in range(rounds):
        a_ms.append(timed(a, calls))
        b_ms.append(timed(b, calls))
    ratios = sorted(x / y for x, y in zip(a_ms, b_ms, strict=True))
    return sorted(a_ms)[rounds // 2], sorted(b_ms)[rounds // 2], ratios[rounds // 2]


def chunk_targets(dataset_root: Path, repo_id: str, cfg, pre, count: int) -> tuple[list[dict], torch.Tensor]:
    """The first ``count`` frames with sfm's observation window, and their recorded action chunks
    (normalized, ``(count, chunk, A)``), through the policy's own preprocessor."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    ds = LeRobotDataset(repo_id, root=dataset_root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    step = max(1, len(ds) // count)  # spread over the dataset, not one episode
    batches, targets = [], []
    for i in range(0, step * count, step):
        item = ds[i]
        batch = pre({k: v[None] for k, v in item.items() if isinstance(v, torch.Tensor)})
        targets.append(batch.pop("action")[0])
        batches.append({k: v for k, v in batch.items() if k.startswith("observation.")})
    return batches, torch.stack(targets)


@torch.no_grad()
def ode_steps(ckpt: Path, args) -> list[dict]:
    """Latency and accuracy of sfm's sampler against its number of Euler steps."""
    policy, pre, cfg = load(ckpt)
    batches, targets = chunk_targets(args.dataset_root, args.repo_id, cfg, pre, args.accuracy_frames)
    model = policy.inference_model
    m, length = model.dictionary.num_atoms, model.config.length
    noise = model.config.sigma * torch.randn(
        len(batches), m, length, generator=torch.Generator().manual_seed(0)
    )

    # one forward pass of the velocity network at batch 1: the unit a sampler step costs
    h = model.encode_context(policy._context(batches[0]))
    z, t = noise[:1], torch.zeros(1)
    valid_len = torch.full((1,), float(length))

    @torch.no_grad()  # as in sampling: no autograd graph in either number of the ratio
    def forward() -> None:
        model.velocity_field(z, t, h, None, valid_len)

    def chunks(steps: int) -> torch.Tensor:
        model.config.sample_steps = steps
        out = [policy.predict_action_chunk(b, noise=noise[i : i + 1]) for i, b in enumerate(batches)]
        return torch.cat(out)

    reference = chunks(10)
    rows = []
    for steps in STEP_COUNTS:
        pred = chunks(steps)  # leaves sample_steps at ``steps`` for the timing below
        policy.reset()
        chunk_ms, forward_ms, ratio = timed_pair(
            lambda: policy.predict_action_chunk(batches[0], noise=noise[:1]), forward, args.latency_calls
        )
        rows.append(
            {
                "steps": steps,
                "predict_action_chunk_ms": chunk_ms,
                "ratio_to_one_forward": ratio,
                "velocity_forward_ms": forward_ms,
                "l2_to_recorded": float((pred - targets).norm(dim=-1).mean()),
                "l2_to_10_steps": float((pred - reference).norm(dim=-1).mean()),
            }
        )
    model.config.sample_steps = cfg.sample_steps
    return rows


def closed_loop(ckpt: Path, steps: int, args) -> dict:
    """lerobot-eval with B1's flags at ``steps`` Euler steps."""
    out = args.out / f"eval_steps_{steps}"
    cmd = [
        str(bench_pusht.BIN / "lerobot-eval"),
        f"--policy.path={ckpt}",
        f"--policy.sample_steps={steps}",
        *bench_pusht.EVAL_FLAGS,
        f"--eval.n_episodes={args.eval_episodes}",
        f"--eval.batch_size={min(10, args.eval_episodes)}",
        f"--output_dir={out}",
    ]
    if args.smoke:
        cmd.append("--env.episode_length=10")
    bench_pusht.run(cmd, args.out / f"eval_steps_{steps}.log", timeout=None)
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    return {"pc_success": float(overall["pc_success"]), "avg_max_reward": float(overall["avg_max_reward"])}


def training_batches(cfg, pre, meta, args) -> tuple[list[dict], float]:
    """``--train-batches`` real preprocessed training batches for a policy's config, and seconds per
    batch that LeRobot's dataset took to produce them."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(
        args.repo_id, root=args.dataset_root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    loader = torch.utils.data.DataLoader(
        ds, batch_size=args.batch_size, shuffle=True, generator=torch.Generator().manual_seed(0)
    )
    batches, start = [], time.perf_counter()
    for batch in loader:
        batches.append(batch)
        if len(batches) == args.train_batches:
            break
    data_s = (time.perf_counter() - start) / len(batches)
    return [pre(b) for b in batches], data_s


def training_throughput(policy_name: str, ckpt: Path, args) -> dict:
    """Samples per second of forward + backward + optimizer step, fresh weights of the B1 config."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    _, pre, cfg = load(ckpt)
    meta = LeRobotDatasetMetadata(args.repo_id, root=args.dataset_root)
    batches, data_s = training_batches(cfg, pre, meta, args)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    policy.train()
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())

    def step(batch: dict) -> None:
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    step(batches[0])  # first-batch work (sfm seeds its atoms) and allocator warm-up
    start = time.perf_counter()
    for batch in batches[1:]:
        step(batch)
    update_s = (time.perf_counter() - start) / (len(batches) - 1)
    row = {
        "policy": policy_name,
        "update_s": update_s,
        "samples_per_s": args.batch_size / update_s,
        "data_s_per_batch": data_s,
        "samples_per_s_with_data": args.batch_size / (update_s + data_s),
    }
    if policy_name == "sfm":
        row["profile"] = profile_ops(step, batches[1:], args.profile_ops)
    return row


def profile_ops(step, batches: list[dict], top: int) -> list[dict]:
    """Where a training step's CPU time goes: the ``top`` operators by self time (torch.profiler)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for batch in batches:
            step(batch)
    events = [e for e in prof.key_averages() if not e.key.startswith("autograd::engine")]
    total = sum(e.self_cpu_time_total for e in events)
    ranked = sorted(events, key=lambda e: -e.self_cpu_time_total)[:top]
    return [
        {
            "op": e.key,
            "share": e.self_cpu_time_total / total,
            "ms_per_step": e.self_cpu_time_total / 1e3 / len(batches),
            "calls_per_step": e.count / len(batches),
        }
        for e in ranked
    ]


def tables(result: dict) -> str:
    lat = result["latency"]
    base = next((r for r in lat if r["policy"] == "diffusion"), None)
    lines = [
        "Inference, batch 1, processors excluded:",
        "",
        "| policy | parameters | predict_action_chunk ms | select_action ms | select_action / diffusion |",
        "|---|---|---|---|---|",
    ]
    for r in lat:
        ratio = f"{r['select_action_ms'] / base['select_action_ms']:.2f}x" if base else "n/a"
        lines.append(
            f"| {r['policy']} | {r['n_params'] / 1e6:.2f} M | {r['predict_action_chunk_ms']:.2f} "
            f"| {r['select_action_ms']:.3f} | {ratio} |"
        )
    if result["ode_steps"]:
        closed = result.get("closed_loop") or {}
        lines += [
            "",
            "sfm against its number of Euler steps (accuracy: mean L2 per step, normalized action units):",
            "",
            "| steps | predict_action_chunk ms | / one velocity forward | L2 to recorded chunk "
            "| L2 to 10-step chunk | pc_success | avg_max_reward |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in result["ode_steps"]:
            c = closed.get(str(r["steps"]))
            cl = f"{c['pc_success']:.1f} % | {c['avg_max_reward']:.3f}" if c else "not run | not run"
            lines.append(
                f"| {r['steps']} | {r['predict_action_chunk_ms']:.2f} | {r['ratio_to_one_forward']:.2f}x "
                f"| {r['l2_to_recorded']:.4f} | {r['l2_to_10_steps']:.4f} | {cl} |"
            )
        lines.append(
            f"\n(one velocity-network forward pass: {result['ode_steps'][0]['velocity_forward_ms']:.2f} ms)"
        )
    if result["training"]:
        lines += [
            "",
            f"Training, batch {result['protocol']['batch_size']}, same real batches, optimizer presets:",
            "",
            "| policy | update s/step | samples/s (update) | data s/batch (LeRobot) | samples/s (update + data) |",
            "|---|---|---|---|---|",
        ]
        for r in result["training"]:
            lines.append(
                f"| {r['policy']} | {r['update_s']:.3f} | {r['samples_per_s']:.0f} | {r['data_s_per_batch']:.3f} "
                f"| {r['samples_per_s_with_data']:.0f} |"
            )
        profile = next((r["profile"] for r in result["training"] if r.get("profile")), None)
        if profile:
            lines += [
                "",
                "Where an sfm training step goes (torch.profiler, self CPU time by operator, top ones):",
                "",
                "| operator | share | ms/step | calls/step |",
                "|---|---|---|---|",
            ]
            lines += [
                f"| {p['op']} | {p['share']:.1%} | {p['ms_per_step']:.1f} | {p['calls_per_step']:.0f} |"
                for p in profile
            ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--b1", type=Path, required=True, help="bench_pusht.py --out folder with trained policies"
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--dataset-root", type=Path, default=bench_pusht.REPO / "data" / "pusht_sfm")
    parser.add_argument("--repo-id", default="local/pusht_sfm")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for every measurement")
    parser.add_argument("--latency-calls", type=int, default=100)
    parser.add_argument("--accuracy-frames", type=int, default=64)
    parser.add_argument("--train-batches", type=int, default=11, help="batches per policy (first is warm-up)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument(
        "--profile-ops", type=int, default=12, help="operators listed in the sfm step profile"
    )
    parser.add_argument("--eval-episodes", type=int, default=0, help="closed-loop episodes per step count")
    parser.add_argument(
        "--eval-steps", type=int, nargs="+", default=list(STEP_COUNTS), help="step counts run closed loop"
    )
    parser.add_argument(
        "--smoke", action="store_true", help="few calls and batches: checks the pipeline only"
    )
    args = parser.parse_args(argv)
    package_versions()  # the code and packages this run starts with (read once)
    if args.smoke:
        args.latency_calls, args.accuracy_frames, args.train_batches = 3, 4, 3
        args.batch_size = 8
    torch.set_num_threads(args.threads)
    bench_pusht.THREADS = args.threads  # the closed-loop lerobot-eval runs get the same thread count
    found = [p for p in bench_pusht.POLICIES if (checkpoint(args.b1, p) / "config.json").is_file()]
    if not found:
        raise SystemExit(
            f"no trained policy under {args.b1}: run scripts/bench_pusht.py --out {args.b1} first"
        )
    args.out.mkdir(parents=True, exist_ok=True)

    frames = bench_pusht.observations(args.dataset_root, args.repo_id, 64)
    result: dict = {
        "protocol": {
            "threads": args.threads,
            "batch_size": args.batch_size,
            "latency_calls": args.latency_calls,
            "accuracy_frames": args.accuracy_frames,
            "smoke": args.smoke,
            "packages": package_versions(),
        },
        "latency": [],
        "ode_steps": [],
        "training": [],
    }
    for p in found:
        print(f"[{p}] inference latency ...", flush=True)
        result["latency"].append(
            {"policy": p} | bench_pusht.latency(checkpoint(args.b1, p), frames, args.latency_calls)
        )
        torch.set_num_threads(args.threads)  # latency() pins one thread
    if "sfm" in found:
        print("[sfm] ODE steps ...", flush=True)
        result["ode_steps"] = ode_steps(checkpoint(args.b1, "sfm"), args)
        if args.eval_episodes:
            result["closed_loop"] = {
                str(s): closed_loop(checkpoint(args.b1, "sfm"), s, args) for s in args.eval_steps
            }
    for p in found:
        print(f"[{p}] training throughput ...", flush=True)
        result["training"].append(training_throughput(p, checkpoint(args.b1, p), args))
    md = tables(result)
    result["table"] = md
    (args.out / "results.json").write_text(json.dumps(result, indent=2))
    (args.out / "results.md").write_text(md + "\n")
    print(md)
    if args.smoke:
        print("(smoke run: these numbers say nothing about the methods)")
    return result


if __name__ == "__main__":
    main()
