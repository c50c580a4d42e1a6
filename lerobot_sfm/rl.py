"""The TensorDict / TorchRL layer: keys, PushT envs, rollouts and evaluation, replay data, the library.

Nothing here knows LeRobot; the actor and the loss that wrap the trained policy (and its
normalization) live in ``policies/lerobot_policy_sfm/torchrl_sfm.py`` and plug into these helpers.
No other ``lerobot_sfm`` module imports this one, and this one imports torchrl and tensordict only
inside the functions that use them: importing ``lerobot_sfm.rl`` (its keys) needs neither.

Keys follow TorchRL's VLA schema (``torchrl.data.vla.schema``): observations under
``("observation", "state")`` / ``("observation", "environment_state")`` shaped ``(*B, n_obs_steps, D)``,
the predicted chunk under ``("vla_action", "chunk")`` ``(*B, H, A)``, the padding mask under
``"action_is_pad"``; SFM's own outputs under ``("sfm", ...)``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from .library import PrimitiveLibrary

if TYPE_CHECKING:
    from tensordict import TensorDict, TensorDictBase
    from tensordict.nn import TensorDictModuleBase

# torchrl.data.vla.schema's keys (a test checks they are still torchrl's)
STATE_KEY = ("observation", "state")
ACTION_CHUNK_KEY = ("vla_action", "chunk")
ACTION_IS_PAD_KEY = "action_is_pad"
ENV_STATE_KEY = ("observation", "environment_state")
EVENTS_KEY = ("sfm", "events")  # (B, M, H) binary onsets of the events that own chunk steps
OWNED_KEY = ("sfm", "owned")  # (B, M, H) steps each of those events owns
NOISE_KEY = ("sfm", "noise")  # (B, M, H) the flow's source sample, read when present
PUSHT_ID = "gym_pusht/PushT-v0"

__all__ = [
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "ENV_STATE_KEY",
    "EVENTS_KEY",
    "NOISE_KEY",
    "OWNED_KEY",
    "STATE_KEY",
    "chunk_noise",
    "chunked_actor",
    "evaluate",
    "library_from_tensordict",
    "library_to_tensordict",
    "load_library_tensordict",
    "make_pusht_env",
    "pusht_replay",
    "save_library_tensordict",
    "training_windows",
]


# ---------------------------------------------------------------------------------- noise


def chunk_noise(td: TensorDictBase, shape: tuple[int, ...], key=NOISE_KEY) -> Tensor | None:
    """The flow's source noise for a chunk: ``td[key]`` when present, zeros under DETERMINISTIC, else None.

    None lets the model draw fresh Gaussian noise (exploration RANDOM, the default).
    """
    from torchrl.envs.utils import ExplorationType, exploration_type

    noise = td.get(key, None)
    if noise is not None:
        if tuple(noise.shape) != tuple(shape):
            raise ValueError(
                f"{key} must be {tuple(shape)} (B, the flow's rows, chunk_size), got {tuple(noise.shape)}"
            )
        return noise
    if exploration_type() == ExplorationType.DETERMINISTIC:
        return torch.zeros(shape, device=td.device)
    return None


# ---------------------------------------------------------------------------------- environments


def _pusht_wrapper():
    import gymnasium as gym

    class PushTInfo(gym.Wrapper):
        """gym-pusht for TorchRL: numpy ``is_success`` in ``info`` (not a Python bool), seeded resets.

        ``seeds`` seeds the first resets in turn (then unseeded), so that env ``i`` of a batch of
        ``b`` can replay lerobot-eval's seeds ``seed + j * b + i`` for its ``j``-th episode.
        """

        def __init__(self, env, seeds=()):
            super().__init__(env)
            self._seeds = iter(seeds)

        def reset(self, *, seed=None, options=None):
            seed = next(self._seeds, None) if seed is None else seed
            obs, info = self.env.reset(seed=seed, options=options)
            return obs, self._info(info)

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs, reward, terminated, truncated, self._info(info)

        @staticmethod
        def _info(info):
            return {"is_success": np.asarray(bool(info.get("is_success", False)))}

    return PushTInfo


def _make_one_pusht(obs_type: str, episode_length: int, seeds: tuple[int, ...]):
    import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
    import gymnasium as gym
    from torchrl.data import Composite, Unbounded
    from torchrl.envs import GymWrapper
    from torchrl.envs.gym_like import default_info_dict_reader

    base = gym.make(PUSHT_ID, obs_type=obs_type, max_episode_steps=episode_length)
    env = GymWrapper(_pusht_wrapper()(base, seeds))
    spec = Composite(is_success=Unbounded((), dtype=torch.bool))
    env.set_info_dict_reader(default_info_dict_reader(["is_success"], spec=spec))
    return env


def make_pusht_env(
    num_envs: int = 1,
    n_obs_steps: int = 2,
    episode_length: int = 300,
    obs_type: str = "environment_state_agent_pos",
    seed: int | None = None,
    max_episodes_per_env: int = 1000,
):
    """A batched PushT env speaking the VLA keys, ready for ``chunked_actor``.

    ``SerialEnv`` of ``num_envs`` gym-pusht envs (``GymWrapper`` over ``gym.make("gym_pusht/PushT-v0")``,
    the same env ``GymEnv`` builds, wrapped to convert ``info``), then ``InitTracker``, float32
    observations renamed ``agent_pos -> ("observation", "state")`` and ``environment_state ->
    ("observation", "environment_state")``, each stacked over the last ``n_obs_steps`` steps as
    ``(num_envs, n_obs_steps, D)`` (the first observation repeated after a reset, as LeRobot's
    observation queue does). With ``seed``, env ``i``'s ``j``-th episode starts from seed
    ``seed + j * num_envs + i``: lerobot-eval's seeds for batch size ``num_envs``.
    """
    from functools import partial

    from torchrl.envs import (
        CatFrames,
        Compose,
        DoubleToFloat,
        InitTracker,
        RenameTransform,
        SerialEnv,
        TransformedEnv,
        UnsqueezeTransform,
    )

    if obs_type != "environment_state_agent_pos":
        raise ValueError(f"obs_type must be 'environment_state_agent_pos' (state policies), got {obs_type!r}")
    fns = []
    for i in range(num_envs):
        seeds = () if seed is None else tuple(seed + j * num_envs + i for j in range(max_episodes_per_env))
        fns.append(partial(_make_one_pusht, obs_type, episode_length, seeds))
    keys = [STATE_KEY, ENV_STATE_KEY]
    transforms = Compose(
        InitTracker(),
        DoubleToFloat(),
        RenameTransform(["agent_pos", "environment_state"], keys),
        UnsqueezeTransform(dim=-2, in_keys=keys, out_keys=keys),
        CatFrames(N=n_obs_steps, dim=-2, in_keys=keys, out_keys=keys),
    )
    return TransformedEnv(SerialEnv(num_envs, fns), transforms)


def chunked_actor(actor: TensorDictModuleBase, chunk_size: int, n_action_steps: int):
    """``MultiStepActorWrapper``: one env action per step from the cached chunk, a new chunk every
    ``n_action_steps`` steps or after a reset (LeRobot's action queue)."""
    from torchrl.modules import MultiStepActorWrapper

    return MultiStepActorWrapper(actor, n_steps=chunk_size, replan_interval=n_action_steps)


@torch.no_grad()
def evaluate(
    env, policy: TensorDictModuleBase, episodes: int, episode_length: int, deterministic: bool = True
) -> dict:
    """Success rate and mean max reward (coverage / 0.95, clipped to 1) over ``episodes`` episodes.

    Runs a ``Collector`` with exploration DETERMINISTIC (zero flow noise; ``deterministic=False``:
    RANDOM, fresh noise every chunk as lerobot-eval draws it) on the batched ``env``
    from ``make_pusht_env``; episodes are ordered as lerobot-eval orders them (episode ``j`` of env
    ``i`` is number ``j * num_envs + i``). Success is gym-pusht's ``is_success`` (coverage > 0.95)
    at any step, as lerobot-eval counts it. ``env`` must be fresh (its resets draw the seeds in
    turn); the collector closes it at the end.
    """
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    b = env.batch_size[0]
    rounds = math.ceil(episodes / b)
    collector = Collector(
        env,
        policy,
        frames_per_batch=b * episode_length,
        total_frames=rounds * b * episode_length,
        exploration_type=ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM,
    )
    done_eps: dict[int, tuple[float, bool]] = {}
    count = [0] * b
    running_max = torch.full((b,), -math.inf)
    running_succ = torch.zeros(b, dtype=torch.bool)
    try:
        for batch in collector:
            reward = batch["next", "reward"].reshape(b, -1)
            success = batch["next", "is_success"].reshape(b, -1)
            done = batch["next", "done"].reshape(b, -1)
            for t in range(reward.shape[1]):
                running_max = torch.maximum(running_max, reward[:, t])
                running_succ |= success[:, t]
                for i in torch.nonzero(done[:, t]).flatten().tolist():
                    done_eps[count[i] * b + i] = (float(running_max[i]), bool(running_succ[i]))
                    count[i] += 1
                    running_max[i], running_succ[i] = -math.inf, False
    finally:
        collector.shutdown()
    order = sorted(k for k in done_eps if k < episodes)
    if len(order) < episodes:
        raise RuntimeError(f"only {len(order)} of {episodes} episodes finished; is episode_length the env's?")
    max_rewards = [done_eps[k][0] for k in order]
    successes = [done_eps[k][1] for k in order]
    return {
        "n_episodes": episodes,
        "pc_success": 100.0 * sum(successes) / episodes,
        "avg_max_reward": sum(max_rewards) / episodes,
        "max_rewards": max_rewards,
        "successes": successes,
    }


# ---------------------------------------------------------------------------------- replay data


def _read_lerobot_columns(dataset_root: Path) -> dict:
    """A local LeRobot v3 dataset's frames as columns (parquet only; no lerobot import)."""
    import pyarrow.parquet as pq

    files = sorted((dataset_root / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(
            f"no parquet files under {dataset_root / 'data'}: is {dataset_root} a LeRobot dataset?"
        )
    table = pq.ParquetDataset(files).read().sort_by("index")
    columns = {}
    for name in table.column_names:
        values = table.column(name).to_pylist()
        if name == "task":
            continue
        columns[name] = torch.as_tensor(np.asarray(values))
    return columns


def pusht_replay(
    dataset_root: str | Path,
    cache_root: str | Path,
    repo_id: str = "local/pusht_sfm",
    slice_len: int = 9,
    batch_size: int = 72,
):
    """``LeRobotExperienceReplay`` over a converted LeRobot dataset, memmapped once under ``cache_root``.

    Samples are flat ``(batch_size,)`` = ``batch_size / slice_len`` contiguous slices of one
    episode each; ``training_windows`` turns them into training windows.
    """
    from torchrl.data.datasets import LeRobotExperienceReplay
    from torchrl.data.datasets.lerobot import lerobot_columns_to_tensordict

    cache = Path(cache_root)
    path = cache / repo_id.replace("/", "_")
    if not path.exists():
        key_map = {"observation.environment_state": ENV_STATE_KEY}
        data = lerobot_columns_to_tensordict(_read_lerobot_columns(Path(dataset_root)), key_map=key_map)
        data.memmap_(path)
    return LeRobotExperienceReplay(
        repo_id, root=cache, download=False, slice_len=slice_len, batch_size=batch_size
    )


def training_windows(sample: TensorDictBase, slice_len: int, n_obs_steps: int, chunk_size: int) -> TensorDict:
    """Slices ``(S * slice_len,)`` to training windows ``(S * W,)``, ``W = slice_len - n_obs_steps + 1``.

    Each window holds the ``n_obs_steps`` observations up to its current step ``(N, n_obs_steps, D)``,
    the chunk of actions from it ``("vla_action", "chunk")`` ``(N, chunk_size, A)`` and
    ``action_is_pad`` ``(N, chunk_size)`` (built by ``ActionChunkTransform``; steps past the slice
    are padded and masked), the layout LeRobot's delta indices give a policy.
    """
    from tensordict import TensorDict
    from torchrl.envs.transforms import ActionChunkTransform

    td = sample.reshape(-1, slice_len)
    chunks = ActionChunkTransform(chunk_size, done_key=None)(td.select("action"))
    steps = slice(n_obs_steps - 1, slice_len)
    out = TensorDict(
        {
            ACTION_CHUNK_KEY: chunks.get(ACTION_CHUNK_KEY)[:, steps],
            ACTION_IS_PAD_KEY: chunks.get(ACTION_IS_PAD_KEY)[:, steps],
        },
        batch_size=[td.shape[0], slice_len - n_obs_steps + 1],
    )
    for key in (STATE_KEY, ENV_STATE_KEY):
        if key in td.keys(include_nested=True):
            # (S, W, D, n_obs_steps) -> (S, W, n_obs_steps, D)
            out.set(key, td.get(key).unfold(1, n_obs_steps, 1).transpose(-1, -2).float())
    return out.reshape(-1)


# ---------------------------------------------------------------------------------- the library


def library_to_tensordict(library: PrimitiveLibrary) -> TensorDict:
    """The library as a TensorDict: ``atoms`` ``(M, C, K)``, ``width_logits``, ``usage`` ``(M,)``,
    ``effective_atoms``, ``widths``, and ``alpha`` / ``frame`` / ``scale`` / ``info`` as non-tensor data."""
    from tensordict import NonTensorData, TensorDict

    m = library.atoms.shape[0]
    td = TensorDict(
        {
            "atoms": library.atoms,
            "width_logits": library.width_logits,
            "effective_atoms": library.effective_atoms,
            "widths": library.integer_widths,
        },
        batch_size=[m],
    )
    if library.usage is not None:
        td["usage"] = library.usage.float()
    td = TensorDict({"atoms": td}, batch_size=[])
    for name in ("alpha", "frame", "scale", "info"):
        td[name] = NonTensorData(getattr(library, name))
    return td


def library_from_tensordict(td: TensorDictBase) -> PrimitiveLibrary:
    """The inverse of ``library_to_tensordict`` (derived entries are recomputed, not read)."""
    atoms = td["atoms"]
    usage = atoms.get("usage", None)
    return PrimitiveLibrary(
        atoms=atoms["atoms"].clone(),
        width_logits=atoms["width_logits"].clone(),
        alpha=float(td["alpha"]),
        frame=str(td["frame"]),
        scale=float(td["scale"]),
        usage=None if usage is None else usage.clone(),
        info=dict(td["info"]),
    )


def save_library_tensordict(library: PrimitiveLibrary, directory: str | Path) -> Path:
    """Write the library as a memory-mapped TensorDict under ``directory``."""
    library_to_tensordict(library).memmap(Path(directory))
    return Path(directory)


def load_library_tensordict(directory: str | Path) -> PrimitiveLibrary:
    """Load a library written by ``save_library_tensordict``."""
    from tensordict import TensorDict

    return library_from_tensordict(TensorDict.load_memmap(Path(directory)))
