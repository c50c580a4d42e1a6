"""The SFM policy: LeRobot's policy interface around ``lerobot_sfm.SFMModel``.

Batches arrive normalized (the processor pipeline does it). An action chunk ``(B, chunk_size, A)``
becomes a trajectory ``(B, A, chunk_size)`` in the model's frame (minus the current state when
``config.relative_actions``); the context is the flattened state / environment state / image features
of the last ``n_obs_steps`` observations. The math lives in ``lerobot_sfm``.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from safetensors import SafetensorError
from torch import Tensor

from lerobot_sfm.model import SFMModel, SFMModelConfig, check_finite
from lerobot_sfm.placement import Event
from lerobot_sfm.vision import ImageEncoder

from .configuration_sfm import SFMConfig


class SFMPolicy(PreTrainedPolicy):
    """Action chunks composed from a learned dictionary of motion primitives."""

    config_class = SFMConfig
    name = "sfm"

    def __init__(self, config: SFMConfig, dataset_stats: dict | None = None, **kwargs) -> None:
        """``dataset_stats`` is accepted for LeRobot's factory; normalization lives in the processors."""
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.state_keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in config.input_features]
        self.image_keys = list(config.image_features)
        self.image_encoder = (
            ImageEncoder(config.vision_backbone, config.pretrained_backbone_weights, config.image_feature_dim)
            if self.image_keys
            else None
        )
        per_step = sum(config.input_features[k].shape[0] for k in self.state_keys)
        per_step += len(self.image_keys) * config.image_feature_dim
        action_dim = config.action_feature.shape[0]
        self.model = SFMModel(
            SFMModelConfig(
                channels=action_dim,
                length=config.chunk_size,
                num_atoms=config.num_atoms,
                max_atom_len=config.max_atom_len,
                cond_dim=config.n_obs_steps * per_step,
                dim=config.dim,
                depth=config.depth,
                heads=config.heads,
                context_hidden=config.context_hidden,
                beta=config.beta,
                p_uncond=config.p_uncond,
                guidance=config.guidance,
                sample_steps=config.sample_steps,
                sampler=config.sampler,
                energy=config.energy_weights,
            )
        )
        # saved with the weights, so that a resumed run does not re-seed its atoms
        self.register_buffer("atoms_initialized", torch.tensor(not config.init_atoms_from_data))
        self.last_events: list[list[Event]] | None = None
        self.reset()

    # ------------------------------------------------------------------------------ LeRobot API
    def get_optim_params(self):
        return self.parameters()

    def reset(self) -> None:
        """Clear the observation and action queues (called at every episode start)."""
        self._queues = {
            k: deque(maxlen=self.config.n_obs_steps) for k in (*self.state_keys, *self.image_keys)
        }
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """The joint SFM loss of a normalized training batch: scalar (``"mean"``) or ``(B,)`` (``"none"``)."""
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
        if ACTION not in batch:
            raise ValueError(f"the training batch has no '{ACTION}'; keys are {sorted(batch)}")
        actions = batch[ACTION]
        if actions.dim() == 2:  # a single step instead of a chunk
            actions = actions[:, None]
        check_finite(ACTION, actions)
        x = self._to_model_frame(actions, batch)
        pad = batch.get(f"{ACTION}_is_pad")
        valid = None if pad is None else ~pad.bool()
        if self.training and not bool(self.atoms_initialized):
            self.model.dictionary.init_from_segments(x, valid)
            self.atoms_initialized.fill_(True)
        loss, parts = self.model.loss(x, valid, self._context(batch))
        info = {k: float(v.detach().float().mean()) for k, v in parts.items()}
        return (loss.mean() if reduction == "mean" else loss), info

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """``(B, chunk_size, A)`` normalized actions synthesised from primitives.

        Uses the queued observations after ``select_action`` filled them, else ``batch`` as given
        (``(B, n_obs_steps, ...)`` or, for one step, ``(B, ...)``). ``noise`` ``(B, M, chunk_size)``
        fixes the flow's source sample (zeros: the deterministic chunk). The events behind it are
        left in ``self.last_events``.
        """
        if any(len(self._queues[k]) for k in self._queues if k != ACTION):
            batch = {
                k: torch.stack(list(q), dim=1) for k, q in self._queues.items() if k != ACTION and len(q)
            }
        cond = self._context(batch)
        events = self.model.sample_placement(cond, 1, noise=noise)
        x, _ = self.model.compose(events)
        self.last_events = self.model.decompose(events)
        return self._from_model_frame(x, batch)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """``(B, A)``: the next action, predicting a new chunk every ``n_action_steps`` calls."""
        batch = {k: v for k, v in batch.items() if k != ACTION}
        for key in self._queues:
            if key != ACTION and key in batch:
                check_finite(f"observation '{key}'", batch[key])
        self._queues = populate_queues(self._queues, batch)
        if not self._queues[ACTION]:
            chunk = self.predict_action_chunk(batch, noise=noise)
            self._queues[ACTION].extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
        return self._queues[ACTION].popleft()

    # ------------------------------------------------------------------------------ adapters
    def _steps(self, batch: dict[str, Tensor], key: str, item_dims: int) -> Tensor:
        """``(B, n_obs_steps, ...)`` of feature ``key``: a single step is repeated."""
        if key not in batch:
            raise ValueError(
                f"the batch lacks '{key}', which this policy was built with; keys are {sorted(batch)}"
            )
        value = batch[key]
        if value.dim() == item_dims + 1:
            value = value[:, None]
        if value.dim() != item_dims + 2:
            raise ValueError(f"'{key}' must be (B, n_obs_steps, ...) or (B, ...), got {tuple(value.shape)}")
        n = self.config.n_obs_steps
        if value.shape[1] == 1 and n > 1:
            value = value.expand(-1, n, *value.shape[2:])
        if value.shape[1] != n:
            raise ValueError(f"'{key}' holds {value.shape[1]} observation steps, the policy uses {n}")
        check_finite(f"observation '{key}'", value)
        return value

    def _context(self, batch: dict[str, Tensor]) -> Tensor:
        """``(B, cond_dim)``: the last ``n_obs_steps`` observations, flattened."""
        parts = [self._steps(batch, k, 1).flatten(1) for k in self.state_keys]
        for key in self.image_keys:
            images = self._steps(batch, key, 3)
            b, n = images.shape[:2]
            parts.append(
                self.image_encoder(images.flatten(0, 1)).reshape(b, n * self.config.image_feature_dim)
            )
        return torch.cat(parts, dim=1).to(self.model.dictionary.atoms.dtype)

    def _anchor(self, batch: dict[str, Tensor]) -> Tensor | None:
        """``(B, A)``: the current normalized state in the relative frame, else None."""
        return self._steps(batch, OBS_STATE, 1)[:, -1] if self.config.relative_actions else None

    def _to_model_frame(self, actions: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """``(B, T, A)`` normalized actions to the model's ``(B, A, T)``."""
        anchor = self._anchor(batch)
        if anchor is not None:
            actions = actions - anchor[:, None]
        return actions.transpose(1, 2).to(self.model.dictionary.atoms.dtype)

    def _from_model_frame(self, x: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """The model's ``(B, A, T)`` to ``(B, T, A)`` normalized actions."""
        actions = x.transpose(1, 2)
        anchor = self._anchor(batch)
        return actions if anchor is None else actions + anchor[:, None]

    # ------------------------------------------------------------------------------ checkpoints
    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """Load the weights strictly; a missing, truncated or mismatched file gives a clear error."""
        path = Path(model_file)
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} is missing: the checkpoint folder has no weights. Point --policy.path at a "
                f"'pretrained_model' folder that holds config.json and model.safetensors"
            )
        try:
            return super()._load_as_safetensor(model, model_file, map_location, strict=True)
        except (SafetensorError, OSError, RuntimeError) as e:
            raise ValueError(
                f"cannot load the SFM weights from {path}: the file is truncated, corrupt or does not match "
                f"config.json ({type(e).__name__}: {str(e)[:300]}). Re-save the checkpoint or use another one"
            ) from e
