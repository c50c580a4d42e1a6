"""Configuration of the SFM policy: every knob, its default, and the feature checks."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_sfm.augment import reflection_affine
from lerobot_sfm.flow import check_time_shift
from lerobot_sfm.model import FLOW_OUTPUTS, ONSET_DRAWS, check_flow_draws, check_flow_space

ACTION_FRAMES = ("relative", "displacement", "absolute")
PLACEMENTS = ("encoder", "tiling")
CHUNK_SELECTIONS = ("medoid", "coherent")


@PreTrainedConfig.register_subclass("sfm")
@dataclass
class SFMConfig(PreTrainedConfig):
    """Sparse Compositional Flow Matching as a LeRobot policy.

    An action chunk is a trajectory of ``chunk_size`` steps of the ``A`` action coordinates; the
    model composes it from a learned dictionary of motion primitives, placed by a flow conditioned
    on the last ``n_obs_steps`` observations.

    Inputs: an ``action`` output feature, and at least one of ``observation.state``,
    ``observation.environment_state`` or an image feature (``observation.image*``).

    Args:
        n_obs_steps: observations stacked into the context: the current step and ``n_obs_steps - 1``
            before it. Default 2.
        chunk_size: actions predicted per call, from the current step on; the timeline ``L`` of the
            model. Default 16.
        n_action_steps: actions of each chunk executed before predicting again (``<= chunk_size``).
            Default 8.
        num_atoms: dictionary size ``M``. Default 64.
        max_atom_len: longest primitive ``K`` in steps (``<= chunk_size``). Default 8.
        dim: width of the velocity transformer. Default 64.
        depth: layers of the velocity transformer. Default 2.
        heads: attention heads (must divide ``dim``). Default 4.
        context_hidden: width of the context encoder MLP. Default 256.
        placement: how the dictionary side explains a demonstrated chunk (``SFMModelConfig.placement``):
            ``"encoder"``, amortized onset logits with straight-through onsets (``onset_draw``); ``"tiling"``,
            no parameters, the exact least-energy chain of atoms by dynamic programming. Default
            ``"encoder"``.
        onset_draw: with ``placement="encoder"``, how its logits become events in training
            (``SFMModelConfig.onset_draw``): ``"bernoulli"``, a coin per atom and step, the most
            probable fired atom kept; ``"categorical"``, one draw per step among the atoms and "no
            onset", so an atom's gradient reads "start this atom instead". Default ``"bernoulli"``.
        energy_sparse: ``lambda_s``, cost per event. Default 1.0.
        energy_prim: ``lambda_p``, cost of an owner change inside a smooth stretch. Default 0.01.
        energy_geo: ``lambda_g``, weight of the event-geometry term. Default 0.01.
        energy_eta: temporal-contiguity weight inside the geometry term. Default 0.1.
        energy_rho: exclusivity weight inside the geometry term. Default 0.1.
        energy_tau: smoothness scale of the integrity term, in normalized action units. Default 0.1.
        beta: weight of the flow endpoint's energy in the joint loss. Default 0.1.
        p_uncond: probability of dropping the context in training (classifier-free guidance). Default 0.1.
        observation_noise: std of Gaussian noise added in training to the normalized state and
            environment-state observations the flow is conditioned on (not to the state the actions
            are relative to, nor at inference): robustness to the states a closed loop drifts into.
            Default 0.0 (none).
        mirror_line: ``[px, py, dx, dy]``, a line of symmetry of the task in raw (unnormalized) units:
            in training, each sample is mirrored about it with probability ``mirror_prob`` (every 2-D
            point of the state, environment state and action features reflected; see
            ``lerobot_sfm.augment``), doubling the demonstrations a symmetric task has. PushT's is
            ``lerobot_sfm.data.pusht.MIRROR_LINE``, ``[256, 256, -1, 1]``. Point features only (not with
            image features). Default None (no mirroring).
        mirror_keypoint_order: for the environment state's points, the point whose reflection lands in
            each slot (the left corner of a symmetric object becomes the right one); PushT's T is
            ``MIRROR_KEYPOINT_ORDER``, ``[1, 0, 3, 2, 5, 4, 7, 6]``. Default None (each point keeps its slot).
        mirror_prob: probability that a training sample is mirrored. Default 0.5.
        object_frame: ``[i, j]``, two keypoints of the environment state's 2-D points that fix an
            object's frame (origin at the points' mean, x from point ``i`` to point ``j``): the context
            also gets the agent's position (the state's first two coordinates) in that frame, in the
            state's normalized units, for each observation step (``lerobot_sfm.object_frame``). PushT's
            T is ``lerobot_sfm.data.pusht.OBJECT_FRAME_KEYPOINTS``, ``[0, 1]``. Needs the dataset's stats
            at construction, as lerobot-train passes them. Default None (world coordinates only).
        guidance: guidance scale at sampling, 1 = none. Default 1.0.
        sample_steps: ODE steps at sampling. Default 10.
        sampler: ``"euler"`` or ``"heun"``. Default ``"euler"``.
        time_shift: where along the flow's path training draws its times and the sampler steps
            (``SFMModelConfig.time_shift``, Stable Diffusion 3's shift ``t / (t + s (1 - t))``): above 1
            nearer the noise, where the chunk's dependence on the observation is learned, below 1
            nearer the data. Default 1.0 (uniform).
        flow_draws: noise draws per training chunk in the flow's loss terms, averaged
            (``SFMModelConfig.flow_draws``): a lower-variance flow gradient from the same batch, for
            that many passes of the flow network. Default 1.
        self_condition: the flow network also reads its own previous estimate of the clean
            placement (``SFMModelConfig.self_condition``, Analog Bits' self-conditioning): one more
            network pass per training step, none at inference. Default False.
        sample_temperature: std of the flow's source noise at inference, in units of its training
            std (0: the deterministic chunk, ``Z_0 = 0``, every time). Default 1.0.
        hold_noise: draw the flow's source noise once per episode (at its first chunk, scaled by
            ``sample_temperature``) and reuse it for every chunk until ``reset``: consecutive chunks
            then come from the same point of the source, so a flow whose map varies smoothly with the
            observation keeps to the same mode across replans instead of drawing a new one each time.
            Default False (fresh noise for every chunk).
        decode_continuity, decode_start: with ``placement="tiling"``, the legality energy's continuity
            in the choice of the chunk's chain of atoms at inference (``SFMModel.sample_placement``):
            ``decode_continuity`` prices the gap between neighbouring atoms, ``decode_start`` the gap
            between the first atom and where the previous chunk's plan has got to (at an episode's
            first chunk, the current state when actions are relative to it), each in squared model
            units per unit of distance from the flow's endpoint. Default 0.0 (the nearest chain alone).
        decode_readout: with ``placement="tiling"`` and ``context_probe``, the chunk's chain is also
            priced by its squared error against the context read-out's chunk, in the same units
            (``SFMModel.sample_placement``'s ``target_weight``): the flow's endpoint proposes, the
            read-out of the observation says how far each chain lies from what it reads there; a
            large weight gives the tiling of the read-out's chunk. Default 0.0 (not priced).
        decode_each_step: with ``placement="tiling"`` and the Euler sampler, decode the chain at every
            ODE step, not only at the end: each step heads for the legal chain nearest the flow's
            current endpoint (``SFMModel.sample_placement``'s ``each_step``), priced as above. Costs one
            chain search per step. Default False.
        chunk_candidates: chunks sampled per observation at inference; the one nearest the others (the
            medoid, ``lerobot_sfm.model.medoid``) is used, so the policy follows the mode its samples
            agree on and its chunk is still one composition of atoms. Costs that many flow samples
            (batched). Default 1 (the single sample).
        chunk_select: how one of ``chunk_candidates`` sampled chunks is chosen. ``"medoid"``: the one
            nearest the others. ``"coherent"``: the one nearest the part of the previous chunk that has
            not run yet (its steps from ``n_action_steps`` on, against the new chunk's first steps, in
            normalized action units), so that consecutive chunks keep to one mode instead of switching
            between the modes of independent draws (the backward coherence of Bidirectional Decoding,
            Liu et al., ICLR 2025); an episode's first chunk is the medoid. The previous chunk is the
            one ``select_action`` last ran (TorchRL's ``SFMActor`` keeps no state between calls, so
            there every chunk is the medoid). Default ``"medoid"``.
        temporal_ensemble_coeff: when set, a chunk is predicted at every step and the action is the
            weighted mean of every chunk's prediction for that step, ``w_i = exp(-coeff * i)`` with
            ``i = 0`` the oldest (LeRobot's ``ACTTemporalEnsembler``, ACT's option of the same name, whose
            paper uses 0.01); needs ``n_action_steps=1``. Default None (chunks run as predicted).
        time_tokens: give the flow's velocity network one token per chunk step beside its atom
            tokens (``SFMModelConfig.time_tokens``). Default False.
        context_token: the observation context also enters the flow's network as a token the atom
            tokens attend to, beside AdaLN (``SFMModelConfig.context_token``). Default False.
        flow_output: ``"velocity"``, the flow's network regresses the velocity (METHOD's objective);
            ``"posterior"``, it gives per-step logits over which atom starts there (or none), trained
            with cross-entropy, and the velocity follows from their softmax; ``"endpoint"``, it gives
            the clean placement and the velocity follows from it, regressed as ``"velocity"`` is
            (``SFMModelConfig.flow_output``; both need ``sampler="euler"``). Default ``"velocity"``.
        flow_space: what the flow generates (``SFMModelConfig.flow_space``): ``"placement"``, the
            ``M x chunk_size`` onset matrix (METHOD's); ``"sequence"`` (needs ``placement="tiling"``),
            the tiling's chain of the chunk written as its atom ids, one per slot, trained by
            cross-entropy, so every sample is a legal chain with no nearest-chain decoding (the
            ``decode_*`` options are then refused). On B1 (three trainings, ``docs/benchmarks.md``)
            it trains in half the time and closes the loop level with the placement flow. Default
            ``"placement"``.
        residual: add a small learned correction (context-conditioned conv net) to the composed
            chunk, for precision finer than the atoms; the events stay readable in ``last_events``.
            Default False (the chunk is the atoms' columns verbatim).
        context_probe: weight of a training-only read-out that regresses the action chunk linearly
            from the observation context (``SFMModelConfig.context_probe``), so the context encoder
            learns what the chunk owes to the observation, which the flow's noisy loss tells it little
            of. Chunks are still sampled from the flow and composed of atoms. Default 0.0 (none).
        context_hint: with ``context_probe``, every atom's token in the flow's network also sees how
            well that atom matches the read-out's chunk at each step (``SFMModelConfig.context_hint``).
            Default False.
        detach_target: stop the flow-matching gradient at its target, the dictionary side's placement
            (``SFMModelConfig.detach_target``): the atoms and the placement encoder then learn only to
            account for the actions, not to be easy for the flow to predict. Default False.
        init_atoms_from_data: seed the atoms from segments of the first training batch. Default True.
        learn_atoms: train the atoms and their lengths. False holds the dictionary as it was seeded
            (from data or ``init_library``): the tiling's chains, the flow's targets, then stay put
            through training instead of following atoms that move. Default True.
        ema_decay: keep an exponential moving average of the model's weights, folded in after every
            optimizer step (``SFMPolicy.update``, which lerobot-train calls), with the decay rising as
            ``1 - (1 + updates) ** -0.75`` up to this value (``lerobot_sfm.train.ema_decay_at``); chunks
            are then sampled, and the library published, with the averaged weights. Saved beside the
            trained ones, so ``--resume`` continues both. Default 0.0 (none).
        use_ema: with ``ema_decay > 0``, sample with the averaged weights; False uses the trained ones
            of the same checkpoint (for comparison). Default True.
        init_library: a primitive library (directory or Hub repo id, as ``PrimitiveLibrary.save`` /
            ``push_to_hub`` write it) whose atoms start the dictionary instead of data seeding; its
            ``(M, C, K)`` must equal ``(num_atoms, action dim, max_atom_len)``. Default None.
        dataset_repo_id: the training dataset's repo id, recorded from the dataset metadata when the
            policy is built by ``make_policy`` (for the model card and the library's provenance).
        action_frame: ``"relative"``: the model composes actions minus the current normalized
            ``observation.state`` (when the two have the same size; otherwise absolute);
            ``"displacement"``: per-step differences of those (atoms are translation-invariant pieces
            of motion, the chunk is their cumulative sum from the state); ``"absolute"``: the
            normalized actions themselves. Either way divided by a scale measured on the first
            training batch (``frame_scale``, saved with the weights). Default ``"relative"``.
        vision_backbone: torchvision ResNet used for image features. Default ``"resnet18"``.
        pretrained_backbone_weights: torchvision weight name (e.g. ``"ResNet18_Weights.IMAGENET1K_V1"``,
            needs a network or a filled torch cache); None = random init. Default None.
        image_feature_dim: features per camera and step out of the vision encoder. Default 64.
        normalization_mapping: normalization mode per feature type. VISUAL mean/std, STATE, ENV and
            ACTION min/max to [-1, 1].
        drop_n_last_frames: frames at each episode end never used as the current step, so that most
            chunks are full. Default 7.
        optimizer_lr, optimizer_betas, optimizer_eps, optimizer_weight_decay, optimizer_grad_clip_norm:
            AdamW preset. Defaults 1e-3, (0.9, 0.999), 1e-8, 1e-4, 10.0.
        scheduler_warmup_steps, scheduler_decay_steps, scheduler_decay_lr: cosine decay with warmup
            preset (peak = ``optimizer_lr``). Defaults 500, 100000, 1e-5.
    """

    n_obs_steps: int = 2
    chunk_size: int = 16
    n_action_steps: int = 8

    num_atoms: int = 64
    max_atom_len: int = 8
    dim: int = 64
    depth: int = 2
    heads: int = 4
    context_hidden: int = 256
    placement: str = "encoder"
    onset_draw: str = "bernoulli"

    energy_sparse: float = 1.0
    energy_prim: float = 0.01
    energy_geo: float = 0.01
    energy_eta: float = 0.1
    energy_rho: float = 0.1
    energy_tau: float = 0.1

    beta: float = 0.1
    p_uncond: float = 0.1
    observation_noise: float = 0.0
    mirror_line: list[float] | None = None
    mirror_keypoint_order: list[int] | None = None
    mirror_prob: float = 0.5
    object_frame: list[int] | None = None
    guidance: float = 1.0
    sample_steps: int = 10
    sampler: str = "euler"
    time_shift: float = 1.0
    flow_draws: int = 1
    self_condition: bool = False
    sample_temperature: float = 1.0
    hold_noise: bool = False
    decode_continuity: float = 0.0
    decode_start: float = 0.0
    decode_readout: float = 0.0
    decode_each_step: bool = False
    chunk_candidates: int = 1
    chunk_select: str = "medoid"
    temporal_ensemble_coeff: float | None = None
    time_tokens: bool = False
    context_token: bool = False
    flow_output: str = "velocity"
    flow_space: str = "placement"
    residual: bool = False
    context_probe: float = 0.0
    context_hint: bool = False
    detach_target: bool = False
    init_atoms_from_data: bool = True
    learn_atoms: bool = True
    ema_decay: float = 0.0
    use_ema: bool = True
    init_library: str | None = None
    dataset_repo_id: str | None = None

    action_frame: str = "relative"

    vision_backbone: str = "resnet18"
    pretrained_backbone_weights: str | None = None
    image_feature_dim: int = 64

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    drop_n_last_frames: int = 7

    optimizer_lr: float = 1e-3
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 10.0
    scheduler_warmup_steps: int = 500
    scheduler_decay_steps: int = 100_000
    scheduler_decay_lr: float = 1e-5

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {self.n_obs_steps}")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be in 1..chunk_size ({self.chunk_size})"
            )
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                "temporal_ensemble_coeff averages a chunk predicted at every step: set n_action_steps=1 "
                f"(got {self.n_action_steps}), or leave temporal_ensemble_coeff unset to run chunks as predicted"
            )
        if not 1 <= self.max_atom_len <= self.chunk_size:
            raise ValueError(
                f"max_atom_len ({self.max_atom_len}) must be in 1..chunk_size ({self.chunk_size}): "
                "a primitive cannot be longer than the chunk"
            )
        if self.sample_temperature < 0:
            raise ValueError(
                f"sample_temperature must be >= 0 (0: deterministic chunks), got {self.sample_temperature}"
            )
        if self.observation_noise < 0:
            raise ValueError(f"observation_noise must be >= 0 (0: none), got {self.observation_noise}")
        if self.mirror_line is not None:
            reflection_affine(self.mirror_line, 1)  # raises on a malformed line
            if not 0 < self.mirror_prob <= 1:
                raise ValueError(f"mirror_prob must be in (0, 1], got {self.mirror_prob}")
        elif self.mirror_keypoint_order is not None:
            raise ValueError(
                "mirror_keypoint_order orders the points mirrored about mirror_line: set mirror_line too"
            )
        if self.object_frame is not None and (
            len(self.object_frame) != 2 or min(self.object_frame) < 0 or len(set(self.object_frame)) != 2
        ):
            raise ValueError(
                f"object_frame is two distinct keypoint indices [i, j] (x from point i to point j), got "
                f"{list(self.object_frame)}; PushT's is [0, 1]"
            )
        if self.decode_continuity < 0 or self.decode_start < 0:
            raise ValueError(
                f"decode_continuity and decode_start must be >= 0 (0: not priced), got "
                f"{self.decode_continuity} and {self.decode_start}"
            )
        if (self.decode_continuity or self.decode_start) and self.placement != "tiling":
            raise ValueError(
                "decode_continuity and decode_start price the tiling's chain: set placement='tiling' "
                f"or leave them at 0 (placement is {self.placement!r})"
            )
        if self.decode_readout < 0:
            raise ValueError(f"decode_readout must be >= 0 (0: not priced), got {self.decode_readout}")
        if self.decode_readout and (self.placement != "tiling" or not self.context_probe):
            raise ValueError(
                "decode_readout prices the tiling's chain against the context read-out's chunk: it needs "
                f"placement='tiling' and context_probe > 0 (placement {self.placement!r}, context_probe "
                f"{self.context_probe}); train with them or leave decode_readout at 0"
            )
        if self.decode_each_step and (self.placement != "tiling" or self.sampler != "euler"):
            raise ValueError(
                "decode_each_step decodes the tiling's chain at every Euler step: set placement='tiling' and "
                f"sampler='euler', or leave it off (placement {self.placement!r}, sampler {self.sampler!r})"
            )
        if not 0 <= self.ema_decay < 1:
            raise ValueError(
                f"ema_decay must be in [0, 1) (0: no moving average; 0.999 is usual), got {self.ema_decay}"
            )
        if (
            isinstance(self.chunk_candidates, bool)
            or not isinstance(self.chunk_candidates, int)
            or (self.chunk_candidates < 1)
        ):
            raise ValueError(f"chunk_candidates must be an integer >= 1, got {self.chunk_candidates!r}")
        if self.chunk_select not in CHUNK_SELECTIONS:
            raise ValueError(f"chunk_select must be one of {CHUNK_SELECTIONS}, got {self.chunk_select!r}")
        if self.chunk_select == "coherent" and (
            self.chunk_candidates < 2 or self.n_action_steps == self.chunk_size
        ):
            raise ValueError(
                "chunk_select='coherent' picks, among chunk_candidates > 1 sampled chunks, the one nearest "
                "the previous chunk's steps that have not run, so it needs chunk_candidates >= 2 and "
                f"n_action_steps < chunk_size (got chunk_candidates={self.chunk_candidates}, "
                f"n_action_steps={self.n_action_steps}, chunk_size={self.chunk_size})"
            )
        if self.placement not in PLACEMENTS:
            raise ValueError(
                f"placement must be one of {PLACEMENTS}, got {self.placement!r} (a per-trajectory table "
                f"cannot follow a dataset of chunks)"
            )
        if self.onset_draw not in ONSET_DRAWS:
            raise ValueError(f"onset_draw must be one of {tuple(ONSET_DRAWS)}, got {self.onset_draw!r}")
        if self.flow_output not in FLOW_OUTPUTS:
            raise ValueError(f"flow_output must be one of {FLOW_OUTPUTS}, got {self.flow_output!r}")
        check_flow_space(self)
        chain_pricing = {
            "decode_continuity": self.decode_continuity,
            "decode_start": self.decode_start,
            "decode_readout": self.decode_readout,
            "decode_each_step": self.decode_each_step,
        }
        if self.flow_space == "sequence" and any(chain_pricing.values()):
            raise ValueError(
                f"{', '.join(k for k, v in chain_pricing.items() if v)} price the chain nearest a placement "
                "flow's endpoint; flow_space='sequence' samples the chain itself: leave them at 0"
            )
        if self.flow_output != "velocity" and self.sampler != "euler":
            raise ValueError(
                f"flow_output={self.flow_output!r} samples with sampler='euler' only (got {self.sampler!r}): its "
                "velocity is undefined at t = 1, where Heun's last corrector evaluates it"
            )
        check_flow_draws(self.flow_draws)
        check_time_shift(self.time_shift)
        if self.action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame must be one of {ACTION_FRAMES}, got {self.action_frame!r}")
        if not self.vision_backbone.startswith("resnet"):
            raise ValueError(
                f"vision_backbone must be a torchvision ResNet (e.g. 'resnet18'), got {self.vision_backbone!r}"
            )

    @property
    def energy_weights(self) -> dict[str, float]:
        """The legality energy's weights, keyed as ``lerobot_sfm.energy.EnergyWeights`` names them."""
        names = ("sparse", "prim", "geo", "eta", "rho", "tau")
        return {name: getattr(self, f"energy_{name}") for name in names}

    @property
    def relative_actions(self) -> bool:
        """True when actions are composed relative to the current state (the frame asks, dims equal)."""
        state, action = self.robot_state_feature, self.action_feature
        return (
            self.action_frame in ("relative", "displacement")
            and state is not None
            and action is not None
            and tuple(state.shape) == tuple(action.shape)
        )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
        )

    def validate_features(self) -> None:
        """Raise ``ValueError`` naming the missing feature and how to provide it."""
        if self.action_feature is None:
            raise ValueError(
                f"the SFM policy needs an '{ACTION}' output feature (a 1-D vector per frame); the dataset or "
                f"config has outputs {sorted(self.output_features or {})}: record actions under '{ACTION}' "
                f"or rename them with --rename_map"
            )
        if len(self.action_feature.shape) != 1:
            raise ValueError(
                f"'{ACTION}' must be a 1-D vector per frame, got shape {self.action_feature.shape}"
            )
        if self.robot_state_feature is None and self.env_state_feature is None and not self.image_features:
            raise ValueError(
                f"the SFM policy needs at least one observation: '{OBS_STATE}', '{OBS_ENV_STATE}' or an image "
                f"('observation.image*'); the inputs are {sorted(self.input_features or {})}: add one of them to "
                f"the dataset (e.g. scripts/convert_pusht.py writes all three) or map yours with --rename_map"
            )
        if self.mirror_line is not None:
            self._validate_mirror_features()
        if self.object_frame is not None:
            self._validate_object_frame_features()
        shapes = {tuple(ft.shape) for ft in self.image_features.values()}
        if len(shapes) > 1:
            raise ValueError(f"all image features must have one shape, got {sorted(shapes)}")

    def _validate_mirror_features(self) -> None:
        if self.image_features:
            raise ValueError(
                f"mirror_line reflects point features, not images ({sorted(self.image_features)}): "
                "train without mirror_line, or without the image features"
            )
        features = {
            ACTION: self.action_feature,
            OBS_STATE: self.robot_state_feature,
            OBS_ENV_STATE: self.env_state_feature,
        }
        for key, feature in features.items():
            if feature is not None and (len(feature.shape) != 1 or feature.shape[0] % 2):
                raise ValueError(
                    f"mirror_line reflects 2-D points [x0, y0, x1, y1, ...], but '{key}' has shape "
                    f"{tuple(feature.shape)}: train without mirror_line"
                )
        order = self.mirror_keypoint_order
        if order is not None:
            points = 0 if self.env_state_feature is None else self.env_state_feature.shape[0] // 2
            if sorted(order) != list(range(points)):
                raise ValueError(
                    f"mirror_keypoint_order must be a permutation of the environment state's {points} points "
                    f"(0..{points - 1}), got {list(order)}"
                )

    def _validate_object_frame_features(self) -> None:
        state, env = self.robot_state_feature, self.env_state_feature
        if state is None or env is None:
            raise ValueError(
                f"object_frame places the agent ('{OBS_STATE}') in the frame of the object's keypoints "
                f"('{OBS_ENV_STATE}'), and the inputs are {sorted(self.input_features or {})}: train with both "
                "(scripts/convert_pusht.py writes both), or without object_frame"
            )
        if len(state.shape) != 1 or state.shape[0] < 2:
            raise ValueError(
                f"object_frame reads the agent's (x, y) from the first two coordinates of '{OBS_STATE}', "
                f"which has shape {tuple(state.shape)}: train without object_frame"
            )
        points = env.shape[0] // 2 if len(env.shape) == 1 and env.shape[0] % 2 == 0 else 0
        if not points or max(self.object_frame) >= points:
            raise ValueError(
                f"object_frame {list(self.object_frame)} names keypoints of '{OBS_ENV_STATE}' "
                f"[x0, y0, x1, y1, ...], which has shape {tuple(env.shape)} ({points} points): give indices "
                f"below {points}"
            )

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
