"""Offline chunk errors of an SFM checkpoint: how far its chunks lie from the demonstrated ones.

    python scripts/chunk_errors.py --policy-path runs/b1_base/sfm/train/checkpoints/last/pretrained_model \
        --root data/pusht_sfm --set sample_temperature=0 --set decode_continuity=4,decode_start=4 \
        --set chunk_candidates=8

On ``--frames`` frames drawn at random (``--seed``) from a LeRobotDataset (local root or Hub id),
each with the policy's observation steps and its demonstrated action chunk, prints the squared error
per step in the policy's normalized action units over the first ``n_action_steps`` (what runs
before the policy replans), over the whole chunk, and at step 0, of:

- holding the current state, and continuing its last velocity (when actions live in the state's
  space, ``action_frame`` relative or displacement): what a chunk has to beat to carry information;
- the dictionary's own composition of the demonstrated chunk (its placement inferred from the
  chunk itself): how well the atoms can say it;
- the policy's sampled chunks, once with the checkpoint's inference settings and once per ``--set``
  (comma-separated ``field=value`` of ``bench_args.INFERENCE_FIELDS``: the source noise's
  temperature, the decoding's pricings, how many chunks are sampled and which is kept). Each chunk
  is an episode's first (no earlier plan: ``decode_start`` prices the current state, and
  ``chunk_select=coherent`` keeps the medoid);
- with ``context_probe``, the read-out's own chunk (a linear map of the context features): what the
  context encoder has learnt of the chunk, which the flow may or may not use;
- the same sampling (the checkpoint's settings) from another frame's observation, and from none
  (the flow's null context): how much the chunks owe to what the policy observes;
- the demonstrated chunk of the nearest observation in another episode (among ``--neighbours``
  frames drawn at random; nearest in the policy's normalized observations, flattened; re-anchored
  at the current state when actions are relative to it): how far the observation alone settles the
  chunk, with no model at all.

Frames of the training set measure fit, not closed-loop success: the policy is not rolled out, so
states its own actions lead to are not seen (``lerobot-eval`` is the closed-loop measure).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

from bench_args import parse_settings


def step_errors(pred, target, valid):
    """Squared error per step ``(B, T)``, summed over the action dims, zero on padded steps."""
    return ((pred - target) ** 2).sum(-1) * valid


def summarize(errors, valid, n_action_steps: int) -> tuple[float, float, float]:
    """(first ``n_action_steps`` steps, whole chunk, step 0) means of ``errors`` over valid steps."""
    head = slice(0, n_action_steps)
    return (
        float(errors[:, head].sum() / valid[:, head].sum().clamp(min=1)),
        float(errors.sum() / valid.sum().clamp(min=1)),
        float(errors[:, 0].sum() / valid[:, 0].sum().clamp(min=1)),
    )


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument("--root", type=Path, default=None, help="a local LeRobotDataset root")
    parser.add_argument("--repo-id", default=None, help="dataset repo id (default: the checkpoint's)")
    parser.add_argument("--frames", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="settings", type=parse_settings, action="append", default=[])
    parser.add_argument(
        "--neighbours", type=int, default=4096, help="frames searched for the nearest observation (0: skip)"
    )
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    import numpy as np
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.utils.constants import ACTION, OBS_STATE
    from lerobot_policy_sfm.torchrl_sfm import load_sfm

    policy, pre, _ = load_sfm(args.policy_path)
    cfg = policy.config
    repo_id = args.repo_id or cfg.dataset_repo_id
    if repo_id is None:
        parser.error("the checkpoint records no dataset: pass --repo-id (and --root for a local one)")
    meta = LeRobotDatasetMetadata(repo_id, root=args.root)
    dataset = LeRobotDataset(repo_id, root=args.root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    for flag in ("frames", "neighbours"):
        if getattr(args, flag) > len(dataset):
            parser.error(f"--{flag} {getattr(args, flag)} is more than the dataset's {len(dataset)} frames")
    rng = np.random.default_rng(args.seed)
    keys = [*policy.state_keys, *policy.image_keys, ACTION]

    def load(count: int) -> tuple[dict, torch.Tensor, torch.Tensor]:
        """``count`` random frames: normalized observations and actions, validity, episode ids."""
        items = [dataset[int(i)] for i in rng.choice(len(dataset), count, replace=False)]
        batch = pre({k: torch.stack([item[k] for item in items]) for k in keys})
        valid = ~torch.stack([item[f"{ACTION}_is_pad"] for item in items])
        return batch, valid, torch.stack([torch.as_tensor(item["episode_index"]) for item in items])

    batch, valid, episodes = load(args.frames)
    actions = batch[ACTION]
    observations = {k: v for k, v in batch.items() if k != ACTION}
    n = cfg.n_action_steps

    rows = []

    def add(name: str, chunk) -> None:
        first, whole, step0 = summarize(step_errors(chunk, actions, valid), valid, n)
        rows.append({"chunk": name, f"first {n} steps": first, "whole chunk": whole, "step 0": step0})

    if cfg.relative_actions:
        state = observations[OBS_STATE]
        add("hold the current state", state[:, -1:].expand_as(actions))
        if state.shape[1] > 1:
            velocity = state[:, -1] - state[:, -2]
            steps = torch.arange(1, actions.shape[1] + 1, dtype=actions.dtype)[None, :, None]
            add("constant velocity", state[:, -1:] + velocity[:, None] * steps)
    with torch.no_grad():
        model = policy.inference_model
        x = policy._to_model_frame(actions, observations)
        context = policy._context(observations)  # the flow's condition, the same for every row below
        composed = model.decode(model.infer_placement(x, valid, sample=False), context)
        add(
            "the atoms' composition of the demonstrated chunk",
            policy._from_model_frame(composed, observations),
        )
        for settings in [{}, *args.settings]:
            policy.config = dataclasses.replace(cfg, **settings)  # checked as a config is
            torch.manual_seed(args.seed)
            policy.reset()
            label = ", ".join(f"{k}={v}" for k, v in settings.items()) or "checkpoint's settings"
            add(f"sampled chunk ({label})", policy.predict_action_chunk(observations))
        policy.config = cfg
        if model.context_readout is not None:  # context_probe: what the context says, linearly, with no flow
            read = model.context_readout_trajectory(model.encode_context(context))
            add(
                "the context read-out's chunk (context_probe; trains the context, never sampled)",
                policy._from_model_frame(read, observations),
            )
        # does the flow use its observation? the same sampling, the context of another frame / none
        shuffled = context[torch.randperm(len(context), generator=torch.Generator().manual_seed(args.seed))]
        for name, row_context, guidance in [
            ("another frame's observation as context", shuffled, None),
            ("no observation: the null context, guidance 0", context, 0.0),
        ]:
            torch.manual_seed(args.seed)
            with model.dictionary.frozen():
                events = model.sample_placement(
                    row_context, 1, temperature=cfg.sample_temperature, guidance=guidance
                )
                chunk = policy._from_model_frame(model.decode(events, row_context), observations)
            add(f"sampled chunk, {name}", chunk)

        if args.neighbours:
            pool, _, pool_episodes = load(args.neighbours)
            distance = torch.cdist(context, policy._context(pool))
            distance[episodes[:, None] == pool_episodes[None]] = float("inf")  # not the same demonstration
            nearest = distance.argmin(1)
            chunk = pool[ACTION][nearest]
            if cfg.relative_actions:  # the neighbour's motion from its own state, begun at this one
                chunk = chunk - pool[OBS_STATE][nearest, -1:] + observations[OBS_STATE][:, -1:]
            add("the demonstrated chunk of the nearest observation in another episode", chunk)

    print(f"{args.frames} frames of {repo_id} (seed {args.seed}); squared error per step, normalized units")
    print()
    columns = list(rows[0])
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for row in rows:
        print(f"| {row['chunk']} | " + " | ".join(f"{row[c]:.4f}" for c in columns[1:]) + " |")
    return rows


if __name__ == "__main__":
    main()
