"""The trained SFM policy in TorchRL: a ``TensorDictModule`` actor and a ``LossModule``.

Both wrap a loaded ``SFMPolicy`` with its LeRobot processors, so that TensorDicts carry raw env
units (as TorchRL envs and ``LeRobotExperienceReplay`` give them) while the policy sees the
normalized batches it was trained on. There is no math here: the actor calls
``SFMPolicy.predict_action_chunk`` and the loss calls ``SFMPolicy.forward``, the same functions
``lerobot-eval`` and ``lerobot-train`` run. Keys, envs and rollouts live in ``lerobot_sfm.rl``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from lerobot_sfm.rl import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ENV_STATE_KEY,
    EVENTS_KEY,
    NOISE_KEY,
    OWNED_KEY,
    STATE_KEY,
    chunk_noise,
)

from .modeling_sfm import SFMPolicy

#: LeRobot feature name -> TensorDict key
FEATURE_KEYS: dict[str, NestedKey] = {OBS_STATE: STATE_KEY, OBS_ENV_STATE: ENV_STATE_KEY}


def load_sfm(path: str | Path, device: str = "cpu"):
    """``(policy, preprocessor, postprocessor)`` from a ``pretrained_model`` folder, as lerobot-eval loads them."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    config = PreTrainedConfig.from_pretrained(path)
    config.device = device
    policy = SFMPolicy.from_pretrained(path, config=config)
    policy.eval()
    pre, post = make_pre_post_processors(
        config, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


def _observation_batch(policy: SFMPolicy, td: TensorDictBase) -> dict[str, torch.Tensor]:
    """The policy's observation features read from ``td`` under their VLA keys."""
    missing = [
        FEATURE_KEYS[k] for k in policy.state_keys if FEATURE_KEYS[k] not in td.keys(include_nested=True)
    ]
    if missing or policy.image_keys:
        raise KeyError(
            f"the SFM actor reads {[FEATURE_KEYS[k] for k in policy.state_keys]} (state policies only); "
            f"missing {missing}, images {policy.image_keys}"
        )
    return {k: td.get(FEATURE_KEYS[k]) for k in policy.state_keys}


class SFMActor(TensorDictModuleBase):
    """Reads observations, writes the chunk ``("vla_action", "chunk")`` ``(B, H, A)`` in env units
    and its events ``("sfm", "events")`` / ``("sfm", "owned")`` ``(B, M, H)``.

    Observations are ``(B, n_obs_steps, D)`` (oldest first) or ``(B, D)`` (repeated). The flow's
    noise is ``td[("sfm", "noise")]`` ``(B, M, H)`` when present, zeros under
    ``ExplorationType.DETERMINISTIC``, fresh Gaussian noise otherwise. The policy's own
    observation/action queues are cleared on every call: all state is in the TensorDict.
    ``("sfm", "events")`` marks the onsets that own at least one step: composing them gives the chunk.
    """

    def __init__(self, policy: SFMPolicy, preprocessor, postprocessor, noise_key: NestedKey = NOISE_KEY):
        super().__init__()
        self.policy, self.preprocessor, self.postprocessor = policy, preprocessor, postprocessor
        self.noise_key = noise_key
        self.in_keys = [FEATURE_KEYS[k] for k in policy.state_keys]
        self.out_keys = [ACTION_CHUNK_KEY, EVENTS_KEY, OWNED_KEY]

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        batch = self.preprocessor(_observation_batch(self.policy, td))
        model = self.policy.model
        shape = (td.shape[0], model.config.num_atoms, model.config.length)
        noise_shape = (td.shape[0], model.flow_rows, model.config.length)
        self.policy.reset()
        chunk = self.policy.predict_action_chunk(batch, noise=chunk_noise(td, noise_shape, self.noise_key))
        events = torch.zeros(shape)
        owned = torch.zeros(shape)
        for row, row_events in enumerate(self.policy.last_events):
            for e in row_events:
                events[row, e.atom, e.onset] = 1.0
                owned[row, e.atom, e.onset] = float(e.owned)
        td.set(ACTION_CHUNK_KEY, self.postprocessor(chunk).to(td.device))
        td.set(EVENTS_KEY, events.to(td.device))
        td.set(OWNED_KEY, owned.to(td.device))
        return td


class SFMLoss(LossModule):
    """The SFM training loss on TensorDict batches: ``SFMPolicy.forward`` after LeRobot's normalization.

    Reads observations ``(N, n_obs_steps, D)``, ``("vla_action", "chunk")`` ``(N, H, A)`` and
    ``action_is_pad`` ``(N, H)`` in raw units (``lerobot_sfm.rl.training_windows`` builds them from a
    replay buffer); writes ``loss_sfm`` and the loss parts (``psi_*``, ``flow``, ``events``) as scalars.
    A policy with ``ema_decay`` needs ``policy.update()`` after every optimizer step, as lerobot-train
    calls it: the moving average it samples with follows the training only through that call.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads; change them with ``set_keys``."""

        state: NestedKey = STATE_KEY
        environment_state: NestedKey = ENV_STATE_KEY
        action_chunk: NestedKey = ACTION_CHUNK_KEY
        action_is_pad: NestedKey = ACTION_IS_PAD_KEY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_sfm"]

    def __init__(self, policy: SFMPolicy, preprocessor):
        super().__init__()
        self.policy = policy
        self.preprocessor = preprocessor
        self._set_in_keys()

    def _set_in_keys(self):
        names = {OBS_STATE: "state", OBS_ENV_STATE: "environment_state"}
        keys = [getattr(self.tensor_keys, names[k]) for k in self.policy.state_keys]
        self.in_keys = [*keys, self.tensor_keys.action_chunk, self.tensor_keys.action_is_pad]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        names = {OBS_STATE: self.tensor_keys.state, OBS_ENV_STATE: self.tensor_keys.environment_state}
        batch = {k: td.get(names[k]) for k in self.policy.state_keys}
        batch[ACTION] = td.get(self.tensor_keys.action_chunk)
        batch[f"{ACTION}_is_pad"] = td.get(self.tensor_keys.action_is_pad)
        loss, info = self.policy.forward(self.preprocessor(batch))
        out = {"loss_sfm": loss}
        out.update({k: torch.tensor(v) for k, v in info.items()})
        return TensorDict(out, batch_size=[])
