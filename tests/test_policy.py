"""The LeRobot plugin: the policy API in process, and lerobot-train / lerobot-eval end to end."""

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.configs import PreTrainedConfig  # noqa: E402
from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402
from lerobot_policy_sfm import SFMConfig, SFMPolicy, make_sfm_pre_post_processors  # noqa: E402
from test_pusht_data import REPO_ID, hf_env  # noqa: E402

from lerobot_sfm.model import medoid  # noqa: E402
from lerobot_sfm.placement import Event, event_ends, tile  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BIN = REPO / ".venv" / "bin"
SMALL = dict(
    num_atoms=8, max_atom_len=4, dim=32, depth=1, heads=2, context_hidden=32, chunk_size=8, n_action_steps=4
)
SMALL_CLI = [f"--policy.{k}={v}" for k, v in SMALL.items()]


def features(state=True, env=True, image=False, action=True):
    inputs = {}
    if state:
        inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (2,))
    if env:
        inputs["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (16,))
    if image:
        inputs["observation.image"] = PolicyFeature(FeatureType.VISUAL, (3, 32, 32))
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (2,))} if action else {}
    return dict(input_features=inputs, output_features=outputs)


def make_policy(**kw) -> SFMPolicy:
    torch.manual_seed(0)
    feats = features(**{k: kw.pop(k) for k in ("state", "env", "image", "action") if k in kw})
    return SFMPolicy(SFMConfig(device="cpu", **(SMALL | kw), **feats))  # kw overrides SMALL


def train_batch(b=4, n_obs=2, chunk=8, image=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observation.state": torch.rand(b, n_obs, 2, generator=g) * 2 - 1,
        "observation.environment_state": torch.rand(b, n_obs, 16, generator=g) * 2 - 1,
        "action": (torch.rand(b, chunk, 2, generator=g) * 0.2).cumsum(1) - 0.5,
        "action_is_pad": torch.zeros(b, chunk, dtype=torch.bool),
    }
    batch["action_is_pad"][0, -2:] = True
    if image:
        batch["observation.image"] = torch.rand(b, n_obs, 3, 32, 32, generator=g)
    return batch


def observation(batch, i=-1):
    return {k: v[:, i] for k, v in batch.items() if k.startswith("observation.")}


# ---------------------------------------------------------------------------------- config


def test_config_defaults_and_delta_indices():
    cfg = SFMConfig(device="cpu")
    assert (cfg.n_obs_steps, cfg.chunk_size, cfg.n_action_steps, cfg.num_atoms, cfg.max_atom_len) == (
        2,
        16,
        8,
        64,
        8,
    )
    assert cfg.energy_weights == dict(sparse=1.0, prim=0.01, geo=0.01, eta=0.1, rho=0.1, tau=0.1)
    assert cfg.observation_delta_indices == [-1, 0] and cfg.action_delta_indices == list(range(16))
    assert cfg.reward_delta_indices is None
    assert cfg.get_optimizer_preset().lr == 1e-3 and cfg.get_optimizer_preset().weight_decay == 1e-4
    assert type(cfg.get_scheduler_preset()).__name__ == "CosineDecayWithWarmupSchedulerConfig"
    assert set(cfg.normalization_mapping) == {"VISUAL", "STATE", "ENV", "ACTION"}
    assert PreTrainedConfig.get_choice_class("sfm") is SFMConfig


def test_model_options_reach_the_model():
    """The policy's flow and residual switches are the SFMModel's, not just config fields."""
    changed = dict(
        residual=True,
        detach_target=True,
        time_tokens=True,
        context_token=True,
        placement="tiling",
        flow_output="posterior",
        onset_draw="categorical",
        time_shift=3.0,
    )
    for kw in (dict(), changed):
        model = make_policy(**kw).model
        assert (model.velocity.context_token is not None) == kw.get("context_token", False)
        for name in ("residual", "detach_target", "time_tokens", "context_token"):
            assert getattr(model.config, name) == kw.get(name, False), name
        assert model.config.placement == kw.get("placement", "encoder")
        assert model.config.flow_output == kw.get("flow_output", "velocity")
        assert model.config.onset_draw == kw.get("onset_draw", "bernoulli")
        assert model.config.time_shift == kw.get("time_shift", 1.0)
        assert (model.placement is None) == (kw.get("placement") == "tiling"), "tiling learns no encoder"


def test_learn_atoms_false_holds_the_seeded_dictionary_while_the_flow_trains():
    policy = make_policy(placement="tiling", learn_atoms=False).train()
    batch = train_batch()
    policy(batch)  # the first batch seeds the atoms from its segments
    d = policy.model.dictionary
    seeded = [t.detach().clone() for t in (d.atoms, d.width_logits)]
    flow_before = [p.detach().clone() for p in policy.model.velocity.parameters()]
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    assert not {id(d.atoms), id(d.width_logits)} & {id(p) for p in optimizer.param_groups[0]["params"]}
    for _ in range(3):
        loss, _ = policy(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert all(torch.equal(a, b) for a, b in zip(seeded, (d.atoms, d.width_logits), strict=True))
    moved = [
        not torch.equal(a, b) for a, b in zip(flow_before, policy.model.velocity.parameters(), strict=True)
    ]
    assert any(moved), "the flow still learns"
    assert make_policy().model.dictionary.atoms.requires_grad, "the default learns its atoms"


def train_steps(policy: SFMPolicy, steps: int, lr: float = 1e-2) -> list[list[torch.Tensor]]:
    """``steps`` AdamW steps on one batch, each followed by ``policy.update()`` as in lerobot-train;
    the trained model's parameters after each step."""
    batch = train_batch()
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=lr)
    trained = []
    for _ in range(steps):
        loss, _ = policy(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        trained.append([p.detach().clone() for p in policy.model.parameters()])
    return trained


def same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))


def test_ema_averages_the_trained_weights_samples_with_them_and_round_trips(tmp_path):
    plain, averaged = make_policy(placement="tiling").train(), make_policy(placement="tiling", ema_decay=0.5)
    averaged.train()
    assert plain.model_ema is None and plain.inference_model is plain.model
    trainable = {id(p) for p in averaged.model.parameters() if p.requires_grad}
    assert {id(p) for p in averaged.get_optim_params()} == trainable, "the average is not optimized"
    for policy in (plain, averaged):
        torch.manual_seed(0)
        policy(train_batch())  # seeds the atoms: the average restarts from the seeded model
    assert same_weights(averaged.model_ema, averaged.model)
    expected = [p.detach().clone() for p in averaged.model.parameters()]
    torch.manual_seed(1)
    train_steps(plain, 3)
    torch.manual_seed(1)
    for step, weights in enumerate(train_steps(averaged, 3)):  # the average by hand: decay
        decay = min(0.5, 1 - (1 + step) ** -0.75)  # 1 - (1 + step) ** -0.75, at most 0.5
        expected = [decay * e + (1 - decay) * w for e, w in zip(expected, weights, strict=True)]
    assert int(averaged.ema_updates) == 3
    for e, a in zip(expected, averaged.model_ema.parameters(), strict=True):
        torch.testing.assert_close(a, e)
    # the average is kept beside the training, which it leaves as it was
    assert same_weights(plain.model, averaged.model)

    obs, noise = observation(train_batch(seed=1)), torch.zeros(4, 8, 8)
    averaged.eval(), plain.eval()
    sampled = averaged.predict_action_chunk(obs, noise=noise)
    averaged.config.use_ema = False
    torch.testing.assert_close(
        averaged.predict_action_chunk(obs, noise=noise), plain.predict_action_chunk(obs, noise=noise)
    )
    assert not torch.allclose(sampled, plain.predict_action_chunk(obs, noise=noise)), (
        "sampled with the average"
    )
    averaged.config.use_ema = True
    torch.testing.assert_close(
        averaged.primitive_library().atoms,
        averaged.model_ema.dictionary.atoms.detach(),
        msg="the library is the average's",
    )

    averaged.save_pretrained(tmp_path / "ckpt")
    loaded = SFMPolicy.from_pretrained(tmp_path / "ckpt")
    assert int(loaded.ema_updates) == 3 and loaded.inference_model is loaded.model_ema
    torch.testing.assert_close(loaded.predict_action_chunk(obs, noise=noise), sampled)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(n_action_steps=17), "n_action_steps"),
        (dict(max_atom_len=20), "max_atom_len"),
        (dict(action_frame="x"), "action_frame"),
        (dict(flow_output="x"), "flow_output must be one of"),
        (dict(onset_draw="x"), "onset_draw must be one of"),
        (dict(flow_output="posterior", sampler="heun"), "sampler='euler' only"),
        (dict(flow_output="endpoint", sampler="heun"), "sampler='euler' only"),
        (dict(placement="table"), "placement"),
        (dict(flow_draws=0), "flow_draws must be an integer >= 1"),
        (dict(time_shift=0.0), "time_shift must be > 0"),
        (dict(decode_start=-1.0, placement="tiling"), "decode_continuity and decode_start must be >= 0"),
        (dict(decode_continuity=1.0), "price the tiling's chain"),
        (dict(decode_continuity=-1.0, placement="tiling"), "must be >= 0"),
        (dict(decode_each_step=True), "decode_each_step decodes the tiling's chain"),
        (dict(decode_readout=-1.0), "decode_readout must be >= 0"),
        (dict(decode_readout=1.0, placement="tiling"), "needs placement='tiling' and context_probe > 0"),
        (dict(decode_readout=1.0, context_probe=1.0), "needs placement='tiling' and context_probe > 0"),
        (dict(decode_each_step=True, placement="tiling", sampler="heun"), "sampler='euler'"),
        (dict(chunk_candidates=0), "chunk_candidates must be an integer >= 1"),
        (dict(chunk_select="best"), "chunk_select must be one of"),
        (dict(chunk_select="coherent"), "needs chunk_candidates >= 2"),
        (dict(chunk_select="coherent", chunk_candidates=4, n_action_steps=16), "n_action_steps < chunk_size"),
        (dict(ema_decay=1.0), "ema_decay must be in"),
        (dict(temporal_ensemble_coeff=0.01), "set n_action_steps=1"),
        (dict(observation_noise=-0.1), "observation_noise must be >= 0"),
        (dict(flow_space="sequence"), "it needs placement='tiling'"),
        (dict(flow_space="sequence", placement="tiling", decode_start=1.0), "samples the chain itself"),
        (dict(flow_space="chain"), "flow_space must be one of"),
    ],
)
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        SFMConfig(device="cpu", **kw)


@pytest.mark.parametrize(
    "kw, match",
    [(dict(action=False), "'action' output feature"), (dict(state=False, env=False), "observation.state")],
)
def test_missing_feature_is_named(kw, match):
    with pytest.raises(ValueError, match=match):
        make_policy(**kw)


def test_dataset_lacking_observations_gives_clear_error(tmp_path):
    """make_policy on a dataset with actions but no usable observation names what to add."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy as lerobot_make_policy

    spec = {
        "observation.velocity": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create("local/bad", fps=10, features=spec, root=tmp_path / "bad", use_videos=False)
    for _ in range(3):
        ds.add_frame(
            {"observation.velocity": torch.zeros(2).numpy(), "action": torch.zeros(2).numpy(), "task": "t"}
        )
    ds.save_episode()
    ds.finalize()
    with pytest.raises(ValueError, match="observation.state.*observation.environment_state"):
        lerobot_make_policy(SFMConfig(device="cpu", **SMALL), ds_meta=ds.meta)


# ---------------------------------------------------------------------------------- policy API


def test_forward_reports_loss_and_energy_terms():
    policy = make_policy()
    policy.train()
    assert not bool(policy.atoms_initialized)
    loss, info = policy.forward(train_batch())
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert bool(policy.atoms_initialized), "atoms are seeded from the first training batch"
    assert {"psi_dec", "flow", "psi_flow", "events"} <= set(info)
    assert any(k.startswith("psi_") and k not in ("psi_dec", "psi_flow") for k in info)
    assert all(isinstance(v, float) for v in info.values())
    loss.backward()
    per_sample, _ = policy.forward(train_batch(), reduction="none")
    assert per_sample.shape == (4,)
    assert "atoms_initialized" in policy.state_dict()
    assert list(policy.get_optim_params())
    drawn = make_policy(flow_draws=3)
    assert drawn.model.config.flow_draws == 3, "--policy.flow_draws reaches the model"
    per_sample, _ = drawn.forward(train_batch(), reduction="none")
    assert per_sample.shape == (4,), "several draws still give one loss per chunk"
    probed = make_policy(context_probe=0.5, context_hint=True)
    assert probed.model.config.context_probe == 0.5, "--policy.context_probe reaches the model"
    assert probed.model.velocity.hint_in is not None, "--policy.context_hint reaches the model"
    assert probed.forward(train_batch())[1]["probe"] > 0, "the read-out's loss is logged"
    conditioned = make_policy(self_condition=True)
    assert conditioned.model.velocity.previous_in is not None, "--policy.self_condition reaches the model"
    assert torch.isfinite(conditioned.forward(train_batch())[0])
    assert conditioned.eval().predict_action_chunk(observation(train_batch(seed=1))).isfinite().all()


def test_observation_noise_perturbs_the_flows_context_in_training_only():
    policy = make_policy(observation_noise=0.5)
    batch, seen = train_batch(), []
    original = policy.model.loss
    policy.model.loss = lambda x, valid, cond: seen.append((x, cond)) or original(x, valid, cond)
    policy.train()
    policy.forward(batch)
    policy.forward(batch)
    policy.eval()
    policy.forward(batch)
    clean = policy._context(batch)
    (x1, noisy1), (x2, noisy2), (x3, cond3) = seen
    torch.testing.assert_close(cond3, clean)  # no noise outside training
    assert not torch.equal(noisy1, noisy2), "fresh noise every batch"
    assert 0.4 < float((noisy1 - clean).std()) < 0.6, "of the configured std"
    torch.testing.assert_close(x1, x3)  # the actions stay relative to the true state
    torch.testing.assert_close(x2, x3)


def test_predict_chunk_and_select_action_queue():
    policy = make_policy()
    policy.eval()
    batch = train_batch()
    chunk = policy.predict_action_chunk(observation(batch) | {}, noise=torch.zeros(4, 8, 8))
    assert chunk.shape == (4, 8, 2) and torch.isfinite(chunk).all()
    assert len(policy.last_events) == 4 and all(isinstance(e, Event) for ev in policy.last_events for e in ev)
    policy.reset()
    calls = []
    original = policy.predict_action_chunk
    policy.predict_action_chunk = lambda b, noise=None: calls.append(1) or original(b, noise=noise)
    actions = [policy.select_action(observation(batch)) for _ in range(6)]
    assert all(a.shape == (4, 2) for a in actions)
    assert len(calls) == 2, "a new chunk every n_action_steps (4) calls"


@pytest.mark.parametrize("coeff", [0.01, 0.5, 0.0, -0.3])
def test_temporal_ensemble_predicts_every_step_and_averages_the_chunks(coeff):
    """Offline, by ACT's definition: step t's action is sum_i w_i c_{s_i}[t - s_i] / sum_i w_i over the
    chunks s_0 < s_1 < ... predicted at steps that still cover t, w_i = exp(-coeff * i)."""
    policy = make_policy(n_action_steps=1, temporal_ensemble_coeff=coeff).eval()
    obs, steps, horizon = observation(train_batch(seed=4)), 11, 8  # past the 8-step chunk's cover
    noises = [torch.randn(4, 8, horizon, generator=torch.Generator().manual_seed(i)) for i in range(steps)]
    chunks = [policy.predict_action_chunk(obs, noise=n) for n in noises]
    policy.reset()
    for t in range(steps):
        covering = list(range(max(0, t - horizon + 1), t + 1))
        w = torch.exp(-coeff * torch.arange(len(covering), dtype=torch.float32))
        expected = sum(wi * chunks[s][:, t - s] for wi, s in zip(w, covering, strict=True)) / w.sum()
        action = policy.select_action(obs, noise=noises[t])
        torch.testing.assert_close(action, expected)
        if t > 0:
            assert not torch.allclose(action, chunks[t][:, 0]), "the older chunks count"
    policy.reset()  # a new episode: the new chunk alone
    torch.testing.assert_close(policy.select_action(obs, noise=noises[2]), chunks[2][:, 0])


@pytest.mark.parametrize("frame", ["relative", "displacement"])
def test_chunk_candidates_give_the_medoid_of_that_many_sampled_chunks(frame):
    """The medoid of the chunks as actions, whatever frame the model composes them in."""
    obs = observation(train_batch(seed=3))
    single = make_policy(action_frame=frame).eval()
    several = make_policy(action_frame=frame, chunk_candidates=3).eval()  # the same weights
    noise = torch.randn(4 * 3, 8, 8)  # the candidates of one observation are consecutive rows
    each = torch.stack([single.predict_action_chunk(obs, noise=noise[i::3]) for i in range(3)], 1)
    expected = each[torch.arange(4), medoid(each)]
    torch.testing.assert_close(several.predict_action_chunk(obs, noise=noise), expected)
    assert len(several.last_events) == 4
    assert not torch.equal(each[:, 0], each[:, 1]), "the candidates differ"


def test_coherent_selection_runs_the_candidate_nearest_the_previous_chunks_pending_steps():
    """An episode's first chunk is the candidates' medoid; each later one is the candidate nearest
    the steps of the chunk before it that had not run when it was sampled; reset forgets it."""
    n, steps = 3, 4
    obs = observation(train_batch(seed=3))
    single = make_policy(n_action_steps=steps).eval()
    coherent = make_policy(n_action_steps=steps, chunk_candidates=n, chunk_select="coherent").eval()
    noises = torch.randn(3, 4 * n, 8, 8)  # one draw of candidates per chunk, consecutive rows per observation
    rows = torch.arange(4)

    def candidates(noise):  # (B, n, chunk, A): what each candidate's draw gives alone
        return torch.stack([single.predict_action_chunk(obs, noise=noise[i::n]) for i in range(n)], 1)

    first = candidates(noises[0])
    ran = [coherent.select_action(obs, noise=noises[0])]
    ran += [coherent.select_action(obs) for _ in range(steps - 1)]  # the queue: no new chunk sampled
    expected_first = first[rows, medoid(first)]
    torch.testing.assert_close(torch.stack(ran, 1), expected_first[:, :steps])
    second = candidates(noises[1])
    pending = expected_first[:, steps:]
    distance = (second[:, :, : pending.shape[1]] - pending[:, None]).pow(2).sum((-1, -2))
    expected_second = second[rows, distance.argmin(1)]
    torch.testing.assert_close(coherent.select_action(obs, noise=noises[1]), expected_second[:, 0])
    assert (distance.argmin(1) != medoid(second)).any(), "coherence and consensus pick differently here"
    coherent.reset()  # a new episode: nothing to keep to, the medoid again
    third = candidates(noises[2])
    torch.testing.assert_close(coherent.select_action(obs, noise=noises[2]), third[rows, medoid(third)][:, 0])


def test_decode_start_begins_each_chunk_where_the_previous_plan_has_got_to():
    policy = make_policy(placement="tiling", decode_start=1e6).eval()
    obs = observation(train_batch(seed=2))
    d = policy.model.dictionary
    starts = event_ends(d.effective_atoms().detach(), d.integer_widths().detach())[0]

    def first_atoms():
        return [min(events, key=lambda e: e.onset).atom for events in policy.last_events]

    def nearest(point):
        return ((starts[None] - point[:, None]) ** 2).sum(-1).argmin(1).tolist()

    policy.select_action(obs)
    assert first_atoms() == nearest(torch.zeros(4, 2)), "an episode's first chunk: the current state"
    planned = policy._previous_chunk[:, 4].clone()  # the plan's action after the 4 that run
    for _ in range(4):  # n_action_steps = 4: the fifth call predicts the next chunk
        policy.select_action(obs)
    anchor = obs["observation.state"]  # relative frame: the chunk is composed around the state
    assert first_atoms() == nearest((planned - anchor) / policy.frame_scale)
    assert first_atoms() != nearest(torch.zeros(4, 2)), "the plan, not the state, decided"
    policy.reset()
    assert policy._previous_chunk is None, "a new episode starts from its state again"


def test_decode_each_step_reaches_the_sampler():
    """``decode_each_step`` is the sampler's ``each_step``: the same weights and noise give another
    chunk with it than without, and with it exactly the chunk of the sampler called that way."""
    plain = make_policy(placement="tiling").eval()
    with torch.no_grad():  # an untrained head predicts zero velocity, where the option changes nothing
        for p in plain.model.velocity.parameters():
            p.add_(0.3 * torch.randn_like(p))
    snapped = make_policy(placement="tiling", decode_each_step=True).eval()
    snapped.load_state_dict(plain.state_dict())
    obs, noise = observation(train_batch(seed=2)), torch.randn(4, 8, 8)
    chunk = snapped.predict_action_chunk(obs, noise=noise)
    assert not torch.equal(chunk, plain.predict_action_chunk(obs, noise=noise))
    events = plain.model.sample_placement(plain._context(obs), noise=noise, each_step=True)
    torch.testing.assert_close(chunk, plain._from_model_frame(plain.model.decode(events), obs))


def test_hold_noise_keeps_one_source_draw_per_episode():
    """With ``hold_noise`` every chunk of an episode is sampled from the noise drawn at its first
    chunk: the same observation gives the same chunk again, until ``reset`` draws anew; without it
    each chunk draws fresh noise. The held draw is scaled by ``sample_temperature`` like any other."""
    obs = observation(train_batch(seed=2))

    def two_chunks(policy):
        chunks = []
        for _ in range(2):
            for _ in range(4):  # n_action_steps = 4: the first call of each four predicts a chunk
                policy.select_action(obs)
            chunks.append(policy._last_placement.clone())
        return chunks

    held = make_policy(hold_noise=True).eval()
    with torch.no_grad():  # an untrained head predicts zero velocity: give the flow something to say
        for p in held.model.velocity.parameters():
            p.add_(0.3 * torch.randn_like(p))
    first, second = two_chunks(held)
    assert torch.equal(first, second), "one episode, one draw"
    noise = held._held_noise.clone()
    torch.testing.assert_close(held.model.sample_placement(held._context(obs), noise=noise), first)
    held.reset()
    assert held._held_noise is None
    assert not torch.equal(two_chunks(held)[0], first), "a new episode draws anew"

    fresh = make_policy().eval()
    fresh.load_state_dict(held.state_dict())
    first, second = two_chunks(fresh)
    assert not torch.equal(first, second), "without it, every chunk draws"
    cold = make_policy(hold_noise=True, sample_temperature=0.0).eval()
    cold.select_action(obs)
    assert not cold._held_noise.any(), "temperature 0: the deterministic source, held"


def test_decode_readout_chooses_the_chain_nearest_the_read_outs_chunk():
    """``decode_readout`` is the sampler's ``target_weight`` with the context read-out's chunk as
    target: priced far above the flow's endpoint, the chunk is the tiling of the read-out's chunk."""
    plain = make_policy(placement="tiling", context_probe=1.0).eval()
    with torch.no_grad():  # a zero-initialised read-out would say the state itself
        for p in plain.model.context_readout.parameters():
            p.add_(0.5 * torch.randn_like(p))
    priced = make_policy(placement="tiling", context_probe=1.0, decode_readout=1e6).eval()
    priced.load_state_dict(plain.state_dict())
    obs, noise = observation(train_batch(seed=2)), torch.randn(4, 8, 8)
    chunk = priced.predict_action_chunk(obs, noise=noise)
    assert not torch.equal(chunk, plain.predict_action_chunk(obs, noise=noise)), "the read-out decided"
    model = plain.model
    read = model.context_readout_trajectory(model.encode_context(plain._context(obs)))
    d = model.dictionary
    events = tile(read, torch.ones(4, 8, dtype=torch.bool), d.effective_atoms(), d.integer_widths(), 0.0)
    torch.testing.assert_close(chunk, plain._from_model_frame(model.decode(events), obs))


@pytest.mark.parametrize("frame", ["relative", "displacement", "absolute"])
def test_action_frames_round_trip_and_calibrate_on_the_first_batch(frame):
    policy = make_policy(action_frame=frame)
    assert policy.config.relative_actions == (frame != "absolute")
    batch = train_batch()
    policy.train()
    policy.forward(batch)  # first batch: measures frame_scale, seeds the atoms
    scale = float(policy.frame_scale)
    x = policy._to_model_frame(batch["action"], batch)
    assert x.shape == (4, 2, 8) and scale != 1.0
    valid = ~batch["action_is_pad"]
    rms = float(x.transpose(1, 2)[valid].pow(2).mean().sqrt())
    assert abs(rms - 1.0) < 1e-4, "model-frame values have unit RMS on the calibration batch"
    torch.testing.assert_close(policy._from_model_frame(x, batch), batch["action"])
    state = batch["observation.state"][:, -1]
    if frame == "displacement":  # step 0 is the move from the current state, the rest step to step
        torch.testing.assert_close(x[:, :, 0] * scale, batch["action"][:, 0] - state)
        torch.testing.assert_close(x[:, :, 1:] * scale, batch["action"].diff(dim=1).transpose(1, 2))
    policy.forward(batch)
    assert float(policy.frame_scale) == scale, "measured once, kept afterwards (and saved with the weights)"
    assert policy.primitive_library().scale == pytest.approx(scale)


def test_image_policy_trains_and_predicts():
    policy = make_policy(image=True)
    policy.train()
    loss, _ = policy.forward(train_batch(image=True))
    loss.backward()
    assert policy.image_encoder.proj.weight.grad is not None
    policy.eval()
    assert policy.predict_action_chunk(observation(train_batch(image=True))).shape == (4, 8, 2)


def test_nan_observation_raises_value_error():
    policy = make_policy()
    policy.eval()
    obs = observation(train_batch())
    obs["observation.environment_state"][1, 3] = float("nan")
    with pytest.raises(ValueError, match="observation.environment_state.*NaN"):
        policy.select_action(obs)
    batch = train_batch()
    batch["observation.state"][0, 0, 0] = float("nan")
    policy.train()
    with pytest.raises(ValueError, match="observation.state"):
        policy.forward(batch)


def test_sample_temperature_zero_gives_the_deterministic_chunk_every_time():
    obs = observation(train_batch(seed=1))
    cold = make_policy(sample_temperature=0.0).eval()
    warm = make_policy().eval()  # the same weights (make_policy seeds), temperature 1
    deterministic = warm.predict_action_chunk(obs, noise=torch.zeros(4, 8, 8))
    torch.testing.assert_close(cold.predict_action_chunk(obs), deterministic, rtol=0, atol=0)
    torch.testing.assert_close(cold.predict_action_chunk(obs), deterministic, rtol=0, atol=0)
    assert not torch.equal(warm.predict_action_chunk(obs), warm.predict_action_chunk(obs)), "1: fresh noise"
    with pytest.raises(ValueError, match="sample_temperature must be >= 0"):
        make_policy(sample_temperature=-1.0)


@pytest.mark.parametrize(
    "time_tokens, placement, flow_output",
    [
        (False, "encoder", "velocity"),
        (True, "encoder", "velocity"),
        (False, "tiling", "posterior"),
        (False, "tiling", "endpoint"),
    ],
)
def test_save_and_load_give_identical_actions(tmp_path, time_tokens, placement, flow_output):
    policy = make_policy(time_tokens=time_tokens, placement=placement, flow_output=flow_output)
    policy.train()
    policy.forward(train_batch())  # seeds the atoms
    policy.eval()
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = SFMPolicy.from_pretrained(tmp_path / "ckpt")
    assert bool(loaded.atoms_initialized) and loaded.config.time_tokens == time_tokens
    assert loaded.config.placement == placement and (loaded.model.placement is None) == (
        placement == "tiling"
    )
    assert (loaded.model.velocity.step_head is not None) == time_tokens
    assert loaded.model.config.flow_output == flow_output
    obs = observation(train_batch(seed=1))
    for noise in (torch.zeros(4, 8, 8), torch.randn(4, 8, 8, generator=torch.Generator().manual_seed(3))):
        torch.testing.assert_close(
            loaded.predict_action_chunk(obs, noise=noise), policy.predict_action_chunk(obs, noise=noise)
        )
    assert loaded.last_events == policy.last_events


def test_missing_or_truncated_weights_give_clear_errors(tmp_path):
    policy = make_policy()
    policy.save_pretrained(tmp_path / "ckpt")
    weights = tmp_path / "ckpt" / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated"):
        SFMPolicy.from_pretrained(tmp_path / "ckpt")
    weights.unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors is missing"):
        SFMPolicy.from_pretrained(tmp_path / "ckpt")


def test_processors_use_lerobot_step_names():
    cfg = SFMConfig(device="cpu", **SMALL, **features())
    stats = {
        k: {"min": torch.zeros(ft.shape), "max": torch.ones(ft.shape)}
        for k, ft in {**cfg.input_features, **cfg.output_features}.items()
    }
    pre, post = make_sfm_pre_post_processors(cfg, dataset_stats=stats)
    assert pre.name == "policy_preprocessor" and post.name == "policy_postprocessor"
    names = [type(s).__name__ for s in pre.steps]
    assert names[-1] == "NormalizerProcessorStep" and "AddBatchDimensionProcessorStep" in names
    assert type(post.steps[0]).__name__ == "UnnormalizerProcessorStep"


# ---------------------------------------------------------------------------------- end to end


def run(cmd: list[str], tmp: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, env=hf_env(tmp), capture_output=True, text=True, timeout=timeout, cwd=REPO)
    assert out.returncode == 0, f"{' '.join(cmd)}\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    return out


def train_cmd(dataset: Path, out: Path, steps: int, *extra: str) -> list[str]:
    return [
        str(BIN / "lerobot-train"),
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={dataset}",
        f"--steps={steps}",
        "--batch_size=8",
        "--num_workers=0",
        "--policy.device=cpu",
        "--save_freq=2",
        "--log_freq=1",
        f"--output_dir={out}",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        *extra,
    ]


@pytest.mark.slow
def test_train_resume_and_eval(pusht_dataset, tmp_path):
    out = tmp_path / "train"
    ema = "--policy.ema_decay=0.9"  # lerobot-train folds every step into the average (policy.update)
    log = run(train_cmd(pusht_dataset, out, 4, "--policy.type=sfm", *SMALL_CLI, ema), tmp_path)
    assert "psi_sparse" in log.stdout + log.stderr, "energy terms appear in the training log"
    ckpt = out / "checkpoints" / "000002" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file() and (out / "checkpoints" / "000004").is_dir()
    assert int(load_file(ckpt / "model.safetensors")["ema_updates"]) == 2

    run(
        [
            str(BIN / "lerobot-train"),
            "--resume=true",
            f"--config_path={ckpt / 'train_config.json'}",
            "--steps=6",
        ],
        tmp_path,
    )
    state = json.loads((out / "checkpoints" / "000006" / "training_state" / "training_step.json").read_text())
    assert state["step"] == 6
    weights = load_file(out / "checkpoints" / "000006" / "pretrained_model" / "model.safetensors")
    assert int(weights["ema_updates"]) == 6, "the resumed run continues the average"

    eval_dir = tmp_path / "eval"
    run(
        eval_cmd(out / "checkpoints" / "last" / "pretrained_model", "environment_state_agent_pos", eval_dir),
        tmp_path,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


def eval_cmd(policy: Path, obs_type: str, out: Path) -> list[str]:
    return [
        str(BIN / "lerobot-eval"),
        f"--policy.path={policy}",
        "--env.type=pusht",
        f"--env.obs_type={obs_type}",
        "--env.episode_length=20",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
        "--policy.device=cpu",
        f"--output_dir={out}",
    ]


@pytest.mark.slow
def test_pixel_policy_trains_and_evaluates(pusht_pixels_dataset, tmp_path):
    """A ResNet-18 (random init) context from observation.image, evaluated on obs_type=pixels_agent_pos."""
    out = tmp_path / "train"
    run(train_cmd(pusht_pixels_dataset, out, 2, "--policy.type=sfm", *SMALL_CLI, "--batch_size=4"), tmp_path)
    policy = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((policy / "config.json").read_text())
    assert set(config["input_features"]) == {"observation.state", "observation.image"}
    run(eval_cmd(policy, "pixels_agent_pos", tmp_path / "eval"), tmp_path)
    assert (tmp_path / "eval" / "eval_info.json").is_file()


@pytest.mark.slow
def test_config_file_trains_with_streaming(pusht_dataset, tmp_path):
    """configs/pusht_sfm.json drives lerobot-train; streaming from a local root needs num_workers >= 1
    on lerobot 0.6.1 (it shards the stream into num_workers pieces, so 0 workers yield no data)."""
    out = tmp_path / "stream"
    cmd = train_cmd(
        pusht_dataset,
        out,
        2,
        f"--config_path={REPO / 'configs' / 'pusht_sfm.json'}",
        "--dataset.streaming=true",
        *SMALL_CLI,
    )
    cmd[cmd.index("--num_workers=0")] = "--num_workers=1"
    run(cmd, tmp_path)
    assert (out / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").is_file()


def test_the_sequence_flow_policy_samples_legal_chains_and_reloads_them(tmp_path):
    """``flow_space="sequence"``: the flow's noise has a row per atom and one for "none"; every
    chunk is the composition of a legal chain of atoms over the whole chunk; save and load give the
    same chunk for the same noise; ``hold_noise`` holds noise of that shape."""
    policy = make_policy(placement="tiling", flow_space="sequence", context_token=True)
    assert policy.model.flow_rows == 9 and policy.model.config.flow_space == "sequence"
    policy.train()
    loss, parts = policy.forward(train_batch())
    assert torch.isfinite(loss) and parts["flow"] > 0
    policy.eval()
    with torch.no_grad():  # an untrained head says zero logits: give the flow something to say
        for p in policy.model.velocity.parameters():
            p.add_(0.3 * torch.randn_like(p))
    obs = observation(train_batch(seed=1))
    noise = torch.randn(4, 9, 8, generator=torch.Generator().manual_seed(3))
    chunk = policy.predict_action_chunk(obs, noise=noise)
    events = policy._last_placement
    widths = policy.model.dictionary.integer_widths().round().long()
    for row in events:
        atoms, onsets = row.nonzero(as_tuple=True)
        order = onsets.argsort()
        starts, ends = onsets[order], onsets[order] + widths[atoms[order]]
        assert starts[0] == 0 and (starts[1:] == ends[:-1]).all() and ends[-1] >= 8
    torch.testing.assert_close(chunk, policy._from_model_frame(policy.model.decode(events), obs))

    policy.save_pretrained(tmp_path / "ckpt")
    loaded = SFMPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.flow_space == "sequence"
    torch.testing.assert_close(loaded.predict_action_chunk(obs, noise=noise), chunk)
    assert loaded.last_events == policy.last_events

    held = make_policy(placement="tiling", flow_space="sequence", hold_noise=True).eval()
    held.select_action(obs)
    assert held._held_noise.shape == (4, 9, 8)
