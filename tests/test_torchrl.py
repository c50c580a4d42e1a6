"""The TorchRL layer: a lerobot-train checkpoint in TorchRL rollouts, training from a replay buffer,
TorchRL eval against lerobot-eval, and the primitive library as a TensorDict."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")

pytest.importorskip("torchrl")

from lerobot_policy_sfm import SFMConfig, SFMPolicy, make_sfm_pre_post_processors  # noqa: E402
from lerobot_policy_sfm.torchrl_sfm import SFMActor, SFMLoss, load_sfm  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from test_policy import SMALL, eval_cmd, features, run  # noqa: E402
from test_pusht_data import REPO_ID  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from lerobot_sfm import rl  # noqa: E402
from lerobot_sfm.library import PrimitiveLibrary  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EPISODE_LENGTH = 50
EPISODES = 2


@pytest.fixture
def checkpoint(sfm_checkpoint) -> Path:
    return sfm_checkpoint


def untrained(seed: int = 0, **options):
    """``(policy, preprocessor, postprocessor)`` in process: untrained, PushT's 0..512 ranges as stats;
    ``options`` are more ``SFMConfig`` fields."""
    torch.manual_seed(seed)
    cfg = SFMConfig(device="cpu", **SMALL, **features(), **options)
    stats = {
        k: {"min": torch.zeros(ft.shape), "max": torch.full(ft.shape, 512.0)}
        for k, ft in {**cfg.input_features, **cfg.output_features}.items()
    }
    policy = SFMPolicy(cfg).eval()
    return (policy, *make_sfm_pre_post_processors(cfg, dataset_stats=stats))


@pytest.fixture(params=["in_process", pytest.param("lerobot_train", marks=pytest.mark.slow)])
def load(request):
    """A factory of fresh ``(policy, pre, post)`` triples, all with the same weights."""
    if request.param == "in_process":
        return untrained
    path = request.getfixturevalue("checkpoint")
    return lambda: load_sfm(path)


def flat_observation(td, t):
    """LeRobot's per-step observation dict from step ``t`` of a TorchRL rollout (the newest frame)."""
    return {
        "observation.state": td["observation", "state"][:, t, -1],
        "observation.environment_state": td["observation", "environment_state"][:, t, -1],
    }


def test_rollout_matches_select_action(load):
    """MultiStepActorWrapper over the actor plays the actions SFMPolicy.select_action plays (zero noise)."""
    policy, pre, post = load()
    cfg = policy.config
    env = rl.make_pusht_env(2, cfg.n_obs_steps, episode_length=EPISODE_LENGTH, seed=1000)
    actor = rl.chunked_actor(SFMActor(policy, pre, post), cfg.chunk_size, cfg.n_action_steps)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(10, actor, break_when_any_done=False)
    env.close()
    assert rollout["observation", "state"].shape == (2, 10, cfg.n_obs_steps, 2)
    assert rollout["vla_action", "chunk"].shape == (2, 10, cfg.chunk_size, 2)

    reference, pre, post = load()
    reference.reset()
    zeros = torch.zeros(2, cfg.num_atoms, cfg.chunk_size)
    for t in range(10):
        action = post(reference.select_action(pre(flat_observation(rollout, t)), noise=zeros))
        torch.testing.assert_close(rollout["action"][:, t], action, rtol=1e-5, atol=1e-4)


def test_actor_noise_key_and_events(load):
    """A noise key overrides exploration; DETERMINISTIC means zero noise; events compose the chunk."""
    policy, pre, post = load()
    cfg = policy.config
    actor = SFMActor(policy, pre, post)
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            ("observation", "state"): torch.rand(3, cfg.n_obs_steps, 2, generator=g) * 400 + 50,
            ("observation", "environment_state"): torch.rand(3, cfg.n_obs_steps, 16, generator=g) * 400 + 50,
        },
        batch_size=[3],
    )
    noise = torch.randn(3, cfg.num_atoms, cfg.chunk_size, generator=g)
    out = actor(td.clone().set(rl.NOISE_KEY, noise))
    reference, pre_ref, post_ref = load()
    obs = {
        "observation.state": td["observation", "state"],
        "observation.environment_state": td["observation", "environment_state"],
    }
    expected = post_ref(reference.predict_action_chunk(pre_ref(obs), noise=noise))
    torch.testing.assert_close(out["vla_action", "chunk"], expected)
    events, owned = out[rl.EVENTS_KEY], out[rl.OWNED_KEY]
    assert events.shape == owned.shape == (3, cfg.num_atoms, cfg.chunk_size)
    assert set(events.unique().tolist()) <= {0.0, 1.0} and (owned.sum((1, 2)) <= cfg.chunk_size).all()
    x, _ = reference.model.compose(events)  # the owning events alone give the same chunk
    chunk = post_ref(reference._from_model_frame(x, pre_ref(obs)))
    torch.testing.assert_close(chunk, expected)

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(td.clone())["vla_action", "chunk"]
    zeros = torch.zeros_like(noise)
    torch.testing.assert_close(det, post_ref(reference.predict_action_chunk(pre_ref(obs), noise=zeros)))


def test_actor_takes_the_sequence_flows_noise():
    """With ``flow_space="sequence"`` the noise key holds a row per atom and one for "none"; the
    events the actor writes are still ``(B, M, chunk_size)``."""
    policy, pre, post = untrained(placement="tiling", flow_space="sequence")
    cfg = policy.config
    actor = SFMActor(policy, pre, post)
    td = TensorDict(
        {
            ("observation", "state"): torch.full((3, cfg.n_obs_steps, 2), 200.0),
            ("observation", "environment_state"): torch.full((3, cfg.n_obs_steps, 16), 300.0),
        },
        batch_size=[3],
    )
    out = actor(td.clone().set(rl.NOISE_KEY, torch.randn(3, cfg.num_atoms + 1, cfg.chunk_size)))
    assert out[rl.EVENTS_KEY].shape == (3, cfg.num_atoms, cfg.chunk_size)
    assert (out[rl.EVENTS_KEY].sum((1, 2)) >= 1).all()
    with pytest.raises(ValueError, match=r"must be \(3, 9, 8\)"):
        actor(td.clone().set(rl.NOISE_KEY, torch.randn(3, cfg.num_atoms, cfg.chunk_size)))


@pytest.mark.slow
def test_replay_buffer_training_lowers_the_loss(checkpoint, pusht_dataset, tmp_path):
    """LeRobotExperienceReplay -> ActionChunkTransform windows -> SFMLoss (SFMPolicy.forward) -> AdamW."""
    policy, pre, _ = load_sfm(checkpoint)
    cfg = policy.config
    slice_len = cfg.n_obs_steps + cfg.chunk_size - 1
    replay = rl.pusht_replay(pusht_dataset, tmp_path / "torchrl", REPO_ID, slice_len, 4 * slice_len)
    torch.manual_seed(0)
    batch = rl.training_windows(replay.sample(), slice_len, cfg.n_obs_steps, cfg.chunk_size)
    assert batch["observation", "state"].shape == (4 * cfg.chunk_size, cfg.n_obs_steps, 2)
    assert batch["vla_action", "chunk"].shape == (4 * cfg.chunk_size, cfg.chunk_size, 2)
    assert batch["action_is_pad"][:, 0].logical_not().all() and batch["action_is_pad"].any()

    loss_fn = SFMLoss(policy, pre)
    loss_fn.set_keys(action_chunk=("vla_action", "chunk"))
    assert ("observation", "environment_state") in loss_fn.in_keys
    policy.train()
    optim = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        out = loss_fn(batch)
        assert {"loss_sfm", "flow", "psi_dec"} <= set(out.keys())
        optim.zero_grad()
        out["loss_sfm"].backward()
        optim.step()
        losses.append(float(out["loss_sfm"].detach()))
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < first, f"loss did not fall: {first:.4f} -> {last:.4f}"


@pytest.mark.slow
def test_torchrl_eval_agrees_with_lerobot_eval(checkpoint, tmp_path):
    """2 episodes x 50 steps from lerobot-eval's seeds (1000, 1001) in both evaluations.

    The initial states are the same (seeds line up); the only difference is the flow's noise:
    lerobot-eval draws it at random, the TorchRL eval uses zeros (DETERMINISTIC). A 4-step policy
    barely moves the T in 50 steps, so max coverage is set by the shared start: success must agree,
    and avg max reward within 0.05 (a few percent of coverage; equal to 1e-6 in our runs).
    """
    eval_dir = tmp_path / "eval"
    cmd = eval_cmd(checkpoint, "environment_state_agent_pos", eval_dir)
    cmd = [
        c for c in cmd if not c.startswith(("--env.episode_length", "--eval.n_episodes", "--eval.batch_size"))
    ]
    cmd += [f"--env.episode_length={EPISODE_LENGTH}", f"--eval.n_episodes={EPISODES}", "--eval.batch_size=2"]
    run(cmd, tmp_path)
    theirs = json.loads((eval_dir / "eval_info.json").read_text())["overall"]

    out = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "eval_torchrl.py"),
            f"--policy-path={checkpoint}",
            f"--episodes={EPISODES}",
            "--batch-size=2",
            f"--episode-length={EPISODE_LENGTH}",
            f"--output={tmp_path / 'torchrl.json'}",
            f"--compare={eval_dir / 'eval_info.json'}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "success:" in out.stdout and "avg max reward" in out.stdout
    ours = json.loads((tmp_path / "torchrl.json").read_text())
    assert ours["n_episodes"] == theirs["n_episodes"] == EPISODES
    assert ours["pc_success"] == theirs["pc_success"]
    assert abs(ours["avg_max_reward"] - theirs["avg_max_reward"]) <= 0.05, (ours, theirs)
    paired = ours["compared_with"]  # --compare read lerobot-eval's episodes back, in the same order
    assert paired["their_avg_max_reward"] == pytest.approx(theirs["avg_max_reward"])
    assert paired["mean_difference"] == pytest.approx(ours["avg_max_reward"] - theirs["avg_max_reward"])
    assert "TorchRL - lerobot-eval per episode" in out.stdout


def test_library_tensordict_round_trip(tmp_path):
    g = torch.Generator().manual_seed(0)
    library = PrimitiveLibrary(
        atoms=torch.randn(6, 2, 4, generator=g),
        width_logits=torch.randn(6, generator=g),
        alpha=3.0,
        frame="displacement",
        scale=2.5,
        usage=torch.arange(6.0),
        info={"dataset": "pusht", "steps": 4},
    )
    td = rl.library_to_tensordict(library)
    assert td["atoms"].batch_size == (6,) and td["atoms", "effective_atoms"].shape == (6, 2, 4)
    rl.save_library_tensordict(library, tmp_path / "lib_td")
    back = rl.load_library_tensordict(tmp_path / "lib_td")
    for name in ("atoms", "width_logits", "usage"):
        torch.testing.assert_close(getattr(back, name), getattr(library, name))
    assert (back.alpha, back.frame, back.scale, back.info) == (3.0, "displacement", 2.5, library.info)
    back.save(tmp_path / "lib")  # and the safetensors artifact agrees
    again = PrimitiveLibrary.load(tmp_path / "lib")
    torch.testing.assert_close(again.effective_atoms, library.effective_atoms)
    assert torch.equal(again.integer_widths, library.integer_widths)


def test_keys_are_torchrls_and_the_method_imports_no_framework():
    """``lerobot_sfm`` (``rl`` included) imports neither LeRobot nor TorchRL nor TensorDict at import
    time, and ``rl``'s copies of the VLA keys are still the ones torchrl's schema defines."""
    from torchrl.data.vla import schema

    assert (rl.STATE_KEY, rl.ACTION_CHUNK_KEY, rl.ACTION_IS_PAD_KEY) == (
        schema.STATE_KEY,
        schema.ACTION_CHUNK_KEY,
        schema.ACTION_IS_PAD_KEY,
    )
    code = (
        "import importlib, pkgutil, sys, lerobot_sfm\n"
        "for m in pkgutil.walk_packages(lerobot_sfm.__path__, 'lerobot_sfm.'):\n"
        "    importlib.import_module(m.name)\n"
        "print(sorted({k.split('.')[0] for k in sys.modules} & {'lerobot', 'torchrl', 'tensordict'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]", f"lerobot_sfm imported {out.stdout.strip()}"
