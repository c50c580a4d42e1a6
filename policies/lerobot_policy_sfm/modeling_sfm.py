"""The SFM policy: LeRobot's policy interface around ``lerobot_sfm.SFMModel``.

Batches arrive normalized (the processor pipeline does it). An action chunk ``(B, chunk_size, A)``
becomes a trajectory ``(B, A, chunk_size)`` in the model's frame (minus the current state when
``config.relative_actions``); the context is the flattened state / environment state / image features
of the last ``n_obs_steps`` observations (with ``config.object_frame``, also the agent's position in the
frame of the environment state's keypoints). The math lives in ``lerobot_sfm``.
"""

from __future__ import annotations

import copy
import json
import os
import tempfile
from collections import deque
from contextvars import ContextVar
from dataclasses import fields
from pathlib import Path

import torch
from draccus.utils import DecodingError
from lerobot.configs import NormalizationMode
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from safetensors import SafetensorError
from torch import Tensor

from lerobot_sfm import hub
from lerobot_sfm.augment import in_normalized_units, mirror_rows, reflection_affine
from lerobot_sfm.library import PrimitiveLibrary, atomic_write, load_library, upload_folder
from lerobot_sfm.model import SFMModel, SFMModelConfig, check_finite, medoid, nearest
from lerobot_sfm.object_frame import in_object_frame
from lerobot_sfm.placement import Event
from lerobot_sfm.train import ema_decay_at, ema_update
from lerobot_sfm.vision import ImageEncoder

from .configuration_sfm import SFMConfig

# True while from_pretrained builds the instance: the weights it loads replace any initial atoms, so
# ``init_library`` is not read again (its source may be gone by then).
_LOADING_PRETRAINED: ContextVar[bool] = ContextVar("sfm_loading_pretrained", default=False)


def _default_frame_scale(state_dict: dict, prefix: str, *args) -> None:
    """Checkpoints saved before ``frame_scale`` existed were trained unscaled: load them with 1."""
    state_dict.setdefault(f"{prefix}frame_scale", torch.tensor(1.0))


def _buffer_name(key: str) -> str:
    return key.replace(".", "_")


def _raw_units(
    dataset_stats: dict, key: str, mode: NormalizationMode, dim: int, option: str
) -> tuple[Tensor, Tensor]:
    """``(scale, shift)``, ``(dim,)`` each, with raw ``= scale * normalized + shift`` as LeRobot's
    normalizer maps ``key`` in ``mode`` (``option`` names the setting that needs raw units)."""

    def stat(name: str) -> Tensor:
        return torch.as_tensor(dataset_stats[key][name], dtype=torch.float32).flatten()

    if mode is NormalizationMode.MIN_MAX:
        span = stat("max") - stat("min")
        return torch.where(span == 0, torch.tensor(1e-8), span) / 2, (stat("max") + stat("min")) / 2
    if mode is NormalizationMode.MEAN_STD:
        return stat("std") + 1e-8, stat("mean")
    if mode is NormalizationMode.IDENTITY:
        return torch.ones(dim), torch.zeros(dim)
    raise ValueError(
        f"{option} supports MIN_MAX, MEAN_STD and IDENTITY normalization, but '{key}' uses {mode}: "
        f"set normalization_mapping for it to one of those, or train without {option}"
    )


class SFMPolicy(PreTrainedPolicy):
    """Action chunks composed from a learned dictionary of motion primitives."""

    config_class = SFMConfig
    name = "sfm"

    def __init__(self, config: SFMConfig, dataset_stats: dict | None = None, **kwargs) -> None:
        """``dataset_stats`` is accepted for LeRobot's factory; normalization lives in the processors."""
        if not isinstance(config, SFMConfig):
            raise ValueError(
                f"SFMPolicy needs an SFMConfig (type 'sfm'), got {type(config).__name__}: load that checkpoint "
                "with its own policy class, or train an SFM policy with --policy.type=sfm"
            )
        super().__init__(config)
        config.validate_features()
        self.config = config
        meta = kwargs.get("dataset_meta")
        if config.dataset_repo_id is None and getattr(meta, "repo_id", None):
            config.dataset_repo_id = str(meta.repo_id)
        self.eval_info: dict | None = None  # numbers for the model card (see set_eval_info)
        self.state_keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in config.input_features]
        self.image_keys = list(config.image_features)
        self.image_encoder = (
            ImageEncoder(config.vision_backbone, config.pretrained_backbone_weights, config.image_feature_dim)
            if self.image_keys
            else None
        )
        per_step = sum(config.input_features[k].shape[0] for k in self.state_keys)
        per_step += len(self.image_keys) * config.image_feature_dim
        per_step += 2 if config.object_frame is not None else 0  # the agent in the object's frame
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
                placement=config.placement,
                onset_draw=config.onset_draw,
                beta=config.beta,
                p_uncond=config.p_uncond,
                guidance=config.guidance,
                sample_steps=config.sample_steps,
                sampler=config.sampler,
                time_shift=config.time_shift,
                flow_draws=config.flow_draws,
                self_condition=config.self_condition,
                time_tokens=config.time_tokens,
                context_token=config.context_token,
                flow_output=config.flow_output,
                flow_space=config.flow_space,
                residual=config.residual,
                context_probe=config.context_probe,
                context_hint=config.context_hint,
                detach_target=config.detach_target,
                energy=config.energy_weights,
            )
        )
        self.model.dictionary.requires_grad_(config.learn_atoms)
        # the moving average of the weights (ema_decay), a frozen copy beside the trained model
        self.model_ema = copy.deepcopy(self.model).requires_grad_(False) if config.ema_decay else None
        if self.model_ema is not None:
            self.register_buffer("ema_updates", torch.tensor(0))
        # saved with the weights, so that a resumed run does not re-seed its atoms
        seeded = not config.init_atoms_from_data or config.init_library is not None
        self.register_buffer("atoms_initialized", torch.tensor(seeded))
        # Normalized action units per model unit: the RMS of the first training batch in the model's
        # frame, so that the energy weights and the matching scale see O(1) values whatever the frame.
        self.register_buffer("frame_scale", torch.tensor(1.0))
        self._register_load_state_dict_pre_hook(_default_frame_scale)
        self.mirror_keys = self._register_mirror(dataset_stats) if config.mirror_line is not None else []
        if config.object_frame is not None:
            self._register_raw_units(dataset_stats, (OBS_STATE, OBS_ENV_STATE), "object_frame")
        if config.init_library is not None and not _LOADING_PRETRAINED.get():
            self._init_from_library(config.init_library)
        self._last_placement: Tensor | None = None
        self._last_events: list[list[Event]] | None = None
        self._previous_chunk: Tensor | None = None  # (B, chunk_size, A): the chunk select_action last ran
        self._held_noise: Tensor | None = None  # the episode's source noise (hold_noise)
        coeff = config.temporal_ensemble_coeff  # LeRobot's own ACT ensembler: the same option, the same math
        self.ensemble = None if coeff is None else ACTTemporalEnsembler(coeff, config.chunk_size)
        self.reset()

    @property
    def last_events(self) -> list[list[Event]] | None:
        """The events (atom, onset, length, owned steps) behind the last predicted chunk, per batch row.

        Decomposed on first read, not in the control loop: reading them out is Python work that a
        policy running at control rate should not pay for on every chunk. (Read with the dictionary
        as it is then: the same atoms unless the policy was trained in between.)
        """
        if self._last_events is None and self._last_placement is not None:
            self._last_events = self.inference_model.decompose(self._last_placement)
        return self._last_events

    @property
    def inference_model(self) -> SFMModel:
        """The weights chunks are sampled with: the moving average when the policy keeps one (and
        ``config.use_ema``), else the trained ones."""
        return self.model_ema if self.model_ema is not None and self.config.use_ema else self.model

    # ------------------------------------------------------------------------------ LeRobot API
    def get_optim_params(self):
        return [p for p in self.parameters() if p.requires_grad]  # learn_atoms=False holds the atoms

    def update(self) -> None:
        """After every optimizer step (lerobot-train calls it): fold the weights into their average."""
        if self.model_ema is not None:
            ema_update(self.model_ema, self.model, ema_decay_at(int(self.ema_updates), self.config.ema_decay))
            self.ema_updates += 1

    def _restart_average(self) -> None:
        """The atoms were seeded: the average starts again from the seeded model."""
        if self.model_ema is not None:
            self.model_ema.load_state_dict(self.model.state_dict())
            self.ema_updates.zero_()

    def reset(self) -> None:
        """Clear the observation and action queues (called at every episode start)."""
        self._queues = {
            k: deque(maxlen=self.config.n_obs_steps) for k in (*self.state_keys, *self.image_keys)
        }
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)
        self._previous_chunk = None
        self._held_noise = None
        if self.ensemble is not None:
            self.ensemble.reset()

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """The joint SFM loss of a normalized training batch: scalar (``"mean"``) or ``(B,)`` (``"none"``)."""
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
        if ACTION not in batch:
            raise ValueError(f"the training batch has no '{ACTION}'; keys are {sorted(batch)}")
        actions = batch[ACTION]
        if actions.dim() == 2:  # a single step instead of a chunk
            actions = actions[:, None]
        action_dim = self.config.action_feature.shape[0]
        if actions.dim() != 3 or actions.shape[-1] != action_dim:
            raise ValueError(
                f"'{ACTION}' must be (B, chunk_size, {action_dim}) as in the policy's config, got "
                f"{tuple(actions.shape)}: the dataset's actions do not match the policy's output feature"
            )
        check_finite(ACTION, actions)
        if self.training and self.mirror_keys:
            batch, actions = self._mirror(batch, actions)
        pad = batch.get(f"{ACTION}_is_pad")
        valid = None if pad is None else ~pad.bool()
        if self.training and not bool(self.atoms_initialized):
            self._calibrate(actions, batch, valid)
        x = self._to_model_frame(actions, batch)
        noise = self.config.observation_noise if self.training else 0.0
        loss, parts = self.model.loss(x, valid, self._context(batch, noise))
        info = {k: float(v.detach().float().mean()) for k, v in parts.items()}
        return (loss.mean() if reduction == "mean" else loss), info

    def _register_mirror(self, dataset_stats: dict | None) -> list[str]:
        """The mirror map (``config.mirror_line``) of each point feature, in the normalized units the
        batches arrive in, as buffers: saved with the weights, so a resumed run mirrors alike."""
        keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in self.config.input_features] + [ACTION]
        for key in keys:
            feature = self.config.output_features[key] if key == ACTION else self.config.input_features[key]
            order = self.config.mirror_keypoint_order if key == OBS_ENV_STATE else None
            matrix, offset = reflection_affine(self.config.mirror_line, feature.shape[0] // 2, order)
            if dataset_stats is not None:
                units = _raw_units(dataset_stats, key, self._mode(feature), feature.shape[0], "mirror_line")
                matrix, offset = in_normalized_units(matrix, offset, *units)
            self.register_buffer(f"mirror_matrix_{_buffer_name(key)}", matrix)
            self.register_buffer(f"mirror_offset_{_buffer_name(key)}", offset)
        # False until the maps are in normalized units: built from the dataset's stats or loaded
        self.register_buffer("mirror_ready", torch.tensor(dataset_stats is not None))
        return keys

    def _mode(self, feature) -> NormalizationMode:
        """How LeRobot's normalizer maps ``feature`` under this config (IDENTITY when unmapped)."""
        return NormalizationMode(self.config.normalization_mapping.get(feature.type.value, "IDENTITY"))

    def _register_raw_units(self, dataset_stats: dict | None, keys: tuple[str, ...], option: str) -> None:
        """``raw_scale_<key>`` / ``raw_shift_<key>`` buffers (raw ``= scale * normalized + shift``) for
        ``option``, which computes in raw units: saved with the weights, so a loaded policy has them."""
        for key in keys:
            feature = self.config.input_features[key]
            dim = feature.shape[0]
            scale, shift = (
                (torch.ones(dim), torch.zeros(dim))
                if dataset_stats is None
                else _raw_units(dataset_stats, key, self._mode(feature), dim, option)
            )
            self.register_buffer(f"raw_scale_{_buffer_name(key)}", scale)
            self.register_buffer(f"raw_shift_{_buffer_name(key)}", shift)
        # False until the units come from the dataset's stats (at construction) or a checkpoint
        self.register_buffer("raw_units_ready", torch.tensor(dataset_stats is not None))

    def _agent_in_object_frame(self, steps: dict[str, Tensor]) -> Tensor:
        """``(B, n_obs_steps, 2)``: the agent's position in the frame of the environment state's
        keypoints (``config.object_frame``), divided by the agent's own normalization scale, from the
        normalized ``(B, n_obs_steps, D)`` state features ``steps``."""
        if not bool(self.raw_units_ready):
            raise ValueError(
                "object_frame computes in the dataset's raw units, and this policy was built without its "
                "stats: train through lerobot-train (which passes them), or build the policy with "
                "SFMPolicy(config, dataset_stats=LeRobotDataset(...).meta.stats)"
            )

        def raw(key: str) -> Tensor:
            name = _buffer_name(key)
            return steps[key] * getattr(self, f"raw_scale_{name}") + getattr(self, f"raw_shift_{name}")

        agent = raw(OBS_STATE)[..., :2]
        keypoints = raw(OBS_ENV_STATE).unflatten(-1, (-1, 2))
        agent_scale = getattr(self, f"raw_scale_{_buffer_name(OBS_STATE)}")[:2].mean()
        return in_object_frame(agent, keypoints, self.config.object_frame) / agent_scale

    def _mirror(self, batch: dict[str, Tensor], actions: Tensor) -> tuple[dict[str, Tensor], Tensor]:
        """A copy of the batch with each sample mirrored with probability ``config.mirror_prob``."""
        if not bool(self.mirror_ready):
            raise ValueError(
                "mirror_line needs the dataset's stats to mirror normalized batches, and this policy was "
                "built without them: train through lerobot-train (which passes them), or build the policy "
                "with SFMPolicy(config, dataset_stats=LeRobotDataset(...).meta.stats)"
            )
        rows = torch.rand(actions.shape[0], device=actions.device) < self.config.mirror_prob
        batch = dict(batch)
        for key in self.mirror_keys:
            matrix = getattr(self, f"mirror_matrix_{_buffer_name(key)}")
            offset = getattr(self, f"mirror_offset_{_buffer_name(key)}")
            if key == ACTION:
                actions = mirror_rows(actions, matrix, offset, rows)
            else:
                batch[key] = mirror_rows(batch[key], matrix, offset, rows)
        return batch, actions

    @torch.no_grad()
    def _calibrate(self, actions: Tensor, batch: dict[str, Tensor], valid: Tensor | None) -> None:
        """First training batch: measure the frame's scale, then seed every atom with a real segment."""
        self.frame_scale.fill_(1.0)
        raw = self._to_model_frame(actions, batch)
        keep = torch.ones(raw.shape[0], raw.shape[2], dtype=torch.bool) if valid is None else valid
        values = raw.transpose(1, 2)[keep.to(raw.device)]
        self.frame_scale.fill_(float(values.pow(2).mean().sqrt().clamp(min=1e-6)) if values.numel() else 1.0)
        self.model.dictionary.init_from_segments(raw / self.frame_scale, valid)
        self._sync_atoms_across_processes()
        self.atoms_initialized.fill_(True)
        self._restart_average()

    @torch.no_grad()
    def _sync_atoms_across_processes(self) -> None:
        """Under multi-process training (accelerate / torchrun) every rank seeds its atoms from its own
        batch; DDP averages gradients but never re-syncs parameters, so take rank 0's atoms everywhere."""
        dist = torch.distributed
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            d = self.model.dictionary
            for tensor in (d.atoms, d.width_logits, self.frame_scale):
                dist.broadcast(tensor.data, src=0)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """``(B, chunk_size, A)`` normalized actions synthesised from primitives.

        Uses the queued observations after ``select_action`` filled them, else ``batch`` as given
        (``(B, n_obs_steps, ...)`` or, for one step, ``(B, ...)``). ``noise`` ``(B * chunk_candidates,
        M, chunk_size)`` fixes the flow's source samples (zeros: the deterministic chunk); without it
        they are drawn with ``config.sample_temperature`` times the training noise's std. With
        ``config.chunk_candidates > 1`` the chunk is one of that many samples (``chunk_select``). With
        ``config.decode_start``, the chunk's chain begins near where the previous chunk's plan has got
        to (see :meth:`select_action`). The events behind it are left in ``self.last_events``.
        """
        if any(len(self._queues[k]) for k in self._queues if k != ACTION):
            batch = {
                k: torch.stack(list(q), dim=1) for k, q in self._queues.items() if k != ACTION and len(q)
            }
        cond = self._context(batch)
        n = self.config.chunk_candidates
        model = self.inference_model
        if noise is None and self.config.hold_noise:
            noise = self._episode_noise(cond.shape[0] * n)
        with model.dictionary.frozen():  # one set of effective atoms for the flow and the synthesis
            events = model.sample_placement(
                cond,
                n,
                noise=noise,
                temperature=self.config.sample_temperature,
                start=self._chunk_start(batch, cond.shape[0]),
                start_weight=self.config.decode_start,
                continuity=self.config.decode_continuity,
                target=self._readout(cond),
                target_weight=self.config.decode_readout,
                each_step=self.config.decode_each_step,
            )
            x = model.decode(events, cond if n == 1 else cond.repeat_interleave(n, dim=0))
        actions = self._from_model_frame(x, batch, repeats=n)
        if n > 1:  # one of the candidates, compared as actions (whatever frame composed them)
            rows = torch.arange(cond.shape[0], device=x.device)
            events, actions = events.unflatten(0, (-1, n)), actions.unflatten(0, (-1, n))
            pick = self._pick(actions)
            events, actions = events[rows, pick], actions[rows, pick]
        self._last_placement, self._last_events = events, None
        return actions

    def _pick(self, candidates: Tensor) -> Tensor:
        """``(B,)``: which of the ``(B, n, chunk_size, A)`` candidate chunks to run (``chunk_select``)."""
        previous = self._previous_chunk
        if self.config.chunk_select == "medoid" or previous is None or previous.shape[0] != len(candidates):
            return medoid(candidates)  # the chunk the samples agree on (also at an episode's first chunk)
        # coherent: nearest the previous chunk's steps that have not run yet, step for step
        pending = previous[:, self.config.n_action_steps :]
        return nearest(candidates[:, :, : pending.shape[1]], pending)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """``(B, A)``: the next action, predicting a new chunk every ``n_action_steps`` calls (every
        call with ``temporal_ensemble_coeff``, whose ensemble of chunks gives the action)."""
        batch = {k: v for k, v in batch.items() if k != ACTION}
        for key in self._queues:
            if key != ACTION and key in batch:
                check_finite(f"observation '{key}'", batch[key])
        self._queues = populate_queues(self._queues, batch)
        if self.ensemble is None and self._queues[ACTION]:
            return self._queues[ACTION].popleft()
        chunk = self.predict_action_chunk(batch, noise=noise)
        n = self.config.n_action_steps
        self._previous_chunk = chunk  # where the next chunk starts (decode_start), or keeps to (coherent)
        if self.ensemble is not None:
            return self.ensemble.update(chunk)
        self._queues[ACTION].extend(chunk[:, :n].transpose(0, 1))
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
        expected = tuple(self.config.input_features[key].shape)
        got = tuple(value.shape[2:])
        if (got != expected) if item_dims == 1 else (got[:1] != expected[:1]):
            raise ValueError(
                f"'{key}' has per-step shape {got} but the policy was built with {expected}: the observations "
                "do not match the policy's config (another robot or dataset?); retrain or use a matching policy"
            )
        check_finite(f"observation '{key}'", value)
        return value

    def _context(self, batch: dict[str, Tensor], noise_std: float = 0.0) -> Tensor:
        """``(B, cond_dim)``: the last ``n_obs_steps`` observations, flattened (and the agent in the
        object's frame, ``object_frame``); ``noise_std`` adds Gaussian noise of that std to those point
        features (``observation_noise`` in training)."""
        steps = {k: self._steps(batch, k, 1) for k in self.state_keys}
        parts = [value.flatten(1) for value in steps.values()]
        if self.config.object_frame is not None:
            parts.append(self._agent_in_object_frame(steps).flatten(1))
        if noise_std:
            parts = [p + noise_std * torch.randn_like(p) for p in parts]
        for key in self.image_keys:
            images = self._steps(batch, key, 3)
            b, n = images.shape[:2]
            parts.append(
                self.image_encoder(images.flatten(0, 1)).reshape(b, n * self.config.image_feature_dim)
            )
        return torch.cat(parts, dim=1).to(self.model.dictionary.atoms.dtype)

    def _anchor(self, batch: dict[str, Tensor]) -> Tensor | None:
        """``(B, A)``: the current normalized state when actions are composed relative to it, else None."""
        return self._steps(batch, OBS_STATE, 1)[:, -1] if self.config.relative_actions else None

    def _episode_noise(self, rows: int) -> Tensor:
        """``(rows, M, chunk_size)`` (``M + 1`` with ``flow_space="sequence"``): the flow's source noise drawn at an episode's first chunk
        (``config.sample_temperature`` times the training std) and reused until :meth:`reset`
        (``hold_noise``), so every chunk of the episode comes from the same point of the source."""
        held = self._held_noise
        if held is None or held.shape[0] != rows:  # a new episode, or a batch of another size
            model = self.inference_model
            shape = (rows, model.flow_rows, self.config.chunk_size)
            std = self.config.sample_temperature * model.config.sigma
            held = std * torch.randn(shape, device=model.dictionary.atoms.device)
            self._held_noise = held
        return held

    def _readout(self, cond: Tensor) -> Tensor | None:
        """``(B, A, chunk_size)``: the context read-out's chunk in the model's frame (``decode_readout``)."""
        if not self.config.decode_readout:
            return None
        model = self.inference_model
        return model.context_readout_trajectory(model.encode_context(cond))

    def _chunk_start(self, batch: dict[str, Tensor], rows: int) -> Tensor | None:
        """``(rows, A)`` in the model's frame: where the next chunk should begin (``decode_start``),
        the previous chunk's next planned action, or at an episode's first chunk the current state
        when actions are relative to it; None when not priced or nothing is known."""
        if not self.config.decode_start:
            return None
        anchor = self._anchor(batch)
        previous = self._previous_chunk
        # the plan's next action (its last when the whole chunk runs)
        reference = (
            None if previous is None else previous[:, min(self.config.n_action_steps, previous.shape[1] - 1)]
        )
        if reference is None or reference.shape[0] != rows:
            reference = anchor  # nothing planned for this batch: begin where the state is
        if reference is None:
            return None
        # step 0 of the model's frame is (a_0 - anchor) / frame_scale in every action frame
        start = reference if anchor is None else reference - anchor
        return (start / self.frame_scale).to(self.model.dictionary.atoms.dtype)

    def _to_model_frame(self, actions: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """``(B, T, A)`` normalized actions to the model's ``(B, A, T)``: minus the anchor, per-step
        differences in the displacement frame, divided by ``frame_scale``."""
        anchor = self._anchor(batch)
        if anchor is not None:
            actions = actions - anchor[:, None]
        if self.config.action_frame == "displacement":  # step 0 moves from the anchor (or the origin)
            actions = actions.diff(dim=1, prepend=torch.zeros_like(actions[:, :1]))
        return (actions / self.frame_scale).transpose(1, 2).to(self.model.dictionary.atoms.dtype)

    def _from_model_frame(self, x: Tensor, batch: dict[str, Tensor], repeats: int = 1) -> Tensor:
        """The model's ``(B * repeats, A, T)`` to ``(B * repeats, T, A)`` normalized actions, ``repeats``
        consecutive rows for each of the batch's ``B`` observations."""
        actions = x.transpose(1, 2) * self.frame_scale
        if self.config.action_frame == "displacement":
            actions = actions.cumsum(dim=1)
        anchor = self._anchor(batch)
        return actions if anchor is None else actions + anchor.repeat_interleave(repeats, dim=0)[:, None]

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

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs):
        """LeRobot's loader (a directory or a Hub repo id, through the Hub cache offline); the saved
        weights are the atoms, so ``init_library`` is not read again."""
        if kwargs.get("config") is None:
            cls._check_config_file(Path(pretrained_name_or_path) / "config.json")
        elif not isinstance(kwargs["config"], SFMConfig):
            raise ValueError(
                f"SFMPolicy needs an SFMConfig (type 'sfm'), got {type(kwargs['config']).__name__}"
            )
        token = _LOADING_PRETRAINED.set(True)
        try:
            return super().from_pretrained(pretrained_name_or_path, **kwargs)
        except DecodingError as err:
            raise ValueError(
                f"{pretrained_name_or_path}: config.json is not a valid SFM config ({err}); re-save the "
                "checkpoint or fix the named fields"
            ) from err
        finally:
            _LOADING_PRETRAINED.reset(token)

    @staticmethod
    def _check_config_file(path: Path) -> None:
        """A local ``config.json`` must be valid JSON of type ``sfm`` with only SFMConfig fields."""
        if not path.is_file():
            return  # a Hub repo id, or a missing file: LeRobot's loader says so
        try:
            raw = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"{path} is not valid JSON ({err}); re-save the checkpoint") from err
        if not isinstance(raw, dict):
            raise ValueError(f"{path} must hold a JSON object, got {type(raw).__name__}")
        if raw.get("type") != SFMPolicy.name:
            raise ValueError(
                f"{path} describes a policy of type {raw.get('type')!r}, not 'sfm': load it with that policy's "
                "class (e.g. lerobot's make_policy / --policy.path), or point at an SFM checkpoint"
            )
        unknown = sorted(set(raw) - {f.name for f in fields(SFMConfig)} - {"type"})
        if unknown:
            raise ValueError(
                f"{path} has keys that SFMConfig does not know: {unknown}; remove them (a newer lerobot_sfm "
                "or another policy wrote this file?)"
            )

    # ------------------------------------------------------------------------------ primitive library
    def _init_from_library(self, source: str) -> None:
        try:
            library = load_library(source)
        except ValueError as err:
            raise ValueError(f"--policy.init_library={source!r}: {err}") from err
        frame = self._library_frame()
        if library.frame != frame:
            raise ValueError(
                f"--policy.init_library={source!r} composes in the {library.frame!r} frame; this policy "
                f"(action_frame={self.config.action_frame!r}) composes action chunks in the {frame!r} frame: "
                "use a library saved by SFMPolicy.primitive_library() of a policy with the same action_frame"
            )
        try:
            library.load_into(self.model.dictionary)
        except ValueError as err:
            raise ValueError(f"--policy.init_library={source!r}: {err}") from err
        self.frame_scale.fill_(library.scale)
        self.atoms_initialized.fill_(True)
        self._restart_average()

    def _library_frame(self) -> str:
        return "displacement" if self.config.action_frame == "displacement" else "position"

    def primitive_library(self) -> PrimitiveLibrary:
        """The atoms chunks are composed from (the moving average's, with ``ema_decay``) as a stand-alone
        ``PrimitiveLibrary`` (scale: normalized action units per model unit)."""
        cfg = self.config

        def spec(features):
            return {k: {"type": ft.type.value, "shape": list(ft.shape)} for k, ft in (features or {}).items()}

        info = {
            "policy": self.name,
            "dataset_repo_id": cfg.dataset_repo_id,
            "action_frame": cfg.action_frame if cfg.relative_actions else "absolute",
            "units": "normalized actions (the policy's normalizer, min/max to [-1, 1])",
            "chunk_size": cfg.chunk_size,
            "n_obs_steps": cfg.n_obs_steps,
            "features": {"input": spec(cfg.input_features), "output": spec(cfg.output_features)},
        }
        return PrimitiveLibrary.from_dictionary(
            self.inference_model.dictionary,
            frame=self._library_frame(),
            scale=float(self.frame_scale),
            info=info,
        )

    def push_library_to_hub(self, repo_id: str, private: bool = False, token: str | None = None) -> str:
        """Upload the primitive library alone as its own Hub repo (``ConnectionError`` when offline)."""
        return self.primitive_library().push_to_hub(repo_id, private=private, token=token)

    def set_eval_info(self, eval_info: str | Path | dict | None) -> None:
        """Numbers for the model card: lerobot-eval's ``eval_info.json`` (path or folder) or a dict."""
        self.eval_info = hub.read_eval_info(eval_info)

    # ------------------------------------------------------------------------------ saving and pushing
    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """Config and weights (LeRobot), then ``primitive_library/``, its picture and the model card.

        The card shows the numbers of ``set_eval_info`` or, when absent, of an ``eval_info.json`` found
        in ``save_directory``.
        """
        from lerobot_sfm.viz import plot_library

        save_directory = Path(save_directory)
        # LeRobot writes config.json and model.safetensors in place; stage them and rename each into
        # place, so that a crash mid-save leaves the previous file (or none), never a half-written one
        with tempfile.TemporaryDirectory(dir=save_directory, prefix=".staging-") as tmp:
            super()._save_pretrained(Path(tmp), state_dict=state_dict)
            for staged in Path(tmp).iterdir():
                os.replace(staged, save_directory / staged.name)
        library = self.primitive_library()
        library.save(save_directory / hub.LIBRARY_DIR)
        png = save_directory / hub.LIBRARY_PNG
        self._plot(library, png, plot_library)
        eval_info = self.eval_info
        if eval_info is None and (save_directory / hub.EVAL_INFO).is_file():
            eval_info = hub.read_eval_info(save_directory / hub.EVAL_INFO)
        repo_id = getattr(self, "_card_repo_id", None) or self.config.repo_id
        card = hub.policy_card(self.config, library.info, eval_info, repo_id=repo_id)
        atomic_write(save_directory / hub.CARD, lambda p: Path(p).write_text(card))

    @staticmethod
    def _plot(library: PrimitiveLibrary, png: Path, plot_library) -> None:
        with tempfile.TemporaryDirectory(dir=png.parent) as tmp:
            out = plot_library(
                library.effective_atoms, library.integer_widths, Path(tmp) / png.name, frame=library.frame
            )
            out.replace(png)

    def push_to_hub(
        self,
        repo_id: str,
        *,
        preprocessor=None,
        postprocessor=None,
        eval_info: str | Path | dict | None = None,
        commit_message: str | None = None,
        private: bool | None = None,
        token: str | None = None,
        branch: str | None = None,
        create_pr: bool | None = None,
        allow_patterns: list[str] | str | None = None,
        ignore_patterns: list[str] | str | None = None,
        delete_patterns: list[str] | str | None = None,
        card_kwargs: dict | None = None,
    ):
        """Upload config, weights, ``primitive_library/``, its picture, the card (with ``eval_info``) and,
        when given, the processors, in one commit. Offline or refused: ``ConnectionError`` naming the repo;
        nothing local is touched (the files are staged in a temporary folder)."""
        if eval_info is not None:
            self.set_eval_info(eval_info)
        with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
            staged = Path(tmp) / "policy"
            self._card_repo_id = repo_id
            try:
                self.save_pretrained(staged)
            finally:
                self._card_repo_id = None
            for processor in (preprocessor, postprocessor):
                if processor is not None:
                    processor.save_pretrained(staged)
            return upload_folder(
                repo_id,
                staged,
                "SFM policy",
                private=private,
                token=token,
                commit_message=commit_message,
                revision=branch,
                create_pr=create_pr,
                allow_patterns=allow_patterns if allow_patterns is not None else hub.UPLOAD_PATTERNS,
                ignore_patterns=ignore_patterns,
                delete_patterns=delete_patterns,
            )

    def push_model_to_hub(self, cfg, peft_model=None, state_dict=None, dataset_meta=None):
        """What ``lerobot-train --policy.push_to_hub=true`` calls at the end of training: the same files
        as LeRobot (config, weights, train config, card) plus the library and its picture. Failures are
        a ``ConnectionError`` that says the checkpoints on disk are kept."""
        if peft_model is not None:
            try:
                return super().push_model_to_hub(cfg, peft_model=peft_model, dataset_meta=dataset_meta)
            except Exception as err:
                raise ConnectionError(
                    f"could not push the SFM policy to {self.config.repo_id!r} ({type(err).__name__}: {err}); "
                    "the checkpoints on disk are kept"
                ) from err
        if dataset_meta is not None and self.config.dataset_repo_id is None:
            self.config.dataset_repo_id = str(dataset_meta.repo_id)
        with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
            staged = Path(tmp) / "policy"
            self.save_pretrained(staged, state_dict=state_dict)
            cfg.save_pretrained(staged)
            return upload_folder(
                self.config.repo_id,
                staged,
                "SFM policy (weights, train config, primitive library, card)",
                private=self.config.private,
                allow_patterns=hub.UPLOAD_PATTERNS,
            )
