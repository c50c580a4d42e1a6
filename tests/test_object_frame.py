"""The agent in the object's frame (``SFMConfig.object_frame``): the math against gym-pusht's own
keypoints, and the policy's context feature checked through LeRobot's own normalizer."""

import numpy as np
import pytest
import torch
from lerobot_policy_sfm import SFMConfig, SFMPolicy, make_sfm_pre_post_processors
from test_augment import pusht_stats
from test_policy import SMALL, features

from lerobot_sfm.data.pusht import OBJECT_FRAME_KEYPOINTS, PushTRenderer
from lerobot_sfm.object_frame import in_object_frame

FRAME = dict(object_frame=list(OBJECT_FRAME_KEYPOINTS))


@pytest.fixture(scope="module")
def block_keypoints():
    renderer = PushTRenderer()

    def keypoints(x, y, angle):  # (8, 2) float64, gym-pusht's keypoints of the block at that pose
        return torch.tensor(renderer.keypoints(np.array([0.0, 0.0, x, y, angle])), dtype=torch.float64).view(
            8, 2
        )

    yield keypoints
    renderer.close()


def rotation(angle: float) -> torch.Tensor:
    return torch.tensor([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


def test_a_point_carried_with_the_block_keeps_its_coordinates(block_keypoints):
    """gym-pusht's keypoints at random poses: a point fixed to the block (its offset from the
    keypoints' mean turned with the block) has the same frame coordinates at every pose, the offset
    itself (the crossbar is along +x at angle 0), and a point fixed in the world does not."""
    upright = block_keypoints(256.0, 256.0, 0.0)
    assert torch.allclose(upright[1] - upright[0], torch.tensor([120.0, 0.0]).double(), atol=1e-4)
    offset = torch.tensor([30.0, -80.0]).double()
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, y, angle = *rng.uniform(100, 400, 2), float(rng.uniform(-np.pi, np.pi))
        keypoints = block_keypoints(x, y, angle)
        carried = keypoints.mean(0) + rotation(angle) @ offset
        assert torch.allclose(in_object_frame(carried, keypoints, (0, 1)), offset, atol=1e-3)
        turned = block_keypoints(x, y, angle + 1.0)
        assert not torch.allclose(in_object_frame(carried, turned, (0, 1)), offset, atol=1.0)


def test_moving_and_turning_the_whole_scene_changes_nothing():
    g = torch.Generator().manual_seed(0)
    points, keypoints = torch.rand(5, 2, generator=g) * 500, torch.rand(5, 8, 2, generator=g) * 500
    turn, shift = rotation(2.0).float(), torch.tensor([40.0, -70.0])
    here = in_object_frame(points, keypoints, (2, 5))
    there = in_object_frame(points @ turn.T + shift, keypoints @ turn.T + shift, (2, 5))
    assert torch.allclose(here, there, atol=1e-3)
    assert torch.allclose(here.norm(dim=-1), (points - keypoints.mean(1)).norm(dim=-1), atol=1e-3)


@pytest.mark.parametrize("mode", ["MIN_MAX", "MEAN_STD"])
def test_the_context_holds_the_agent_in_the_objects_frame_from_normalized_batches(mode):
    """A raw batch, normalized by LeRobot's normalizer: the policy's extra context feature is the raw
    agent in the raw keypoints' frame, over the agent's normalization scale."""
    mapping = {"STATE": mode, "ENV": mode, "ACTION": mode, "VISUAL": "MEAN_STD"}
    cfg = SFMConfig(device="cpu", **SMALL, **features(), **FRAME, normalization_mapping=mapping)
    stats = pusht_stats()
    policy = SFMPolicy(cfg, dataset_stats=stats)
    normalize = make_sfm_pre_post_processors(cfg, dataset_stats=stats)[0].steps[-1]
    g = torch.Generator().manual_seed(1)
    raw = {
        "observation.state": torch.rand(6, 2, 2, generator=g) * 500,
        "observation.environment_state": torch.rand(6, 2, 16, generator=g) * 500,
    }
    normalized = normalize._normalize_observation(dict(raw), inverse=False)
    state_scale = policy.raw_scale_observation_state.mean()
    expected = in_object_frame(
        raw["observation.state"], raw["observation.environment_state"].view(6, 2, 8, 2), (0, 1)
    )
    got = policy._agent_in_object_frame(normalized)
    assert torch.allclose(got * state_scale, expected, atol=1e-2)
    context = policy._context(normalized)
    assert context.shape == (6, 2 * (2 + 16 + 2))  # the state, the keypoints and the agent in the T's frame
    assert torch.allclose(context[:, -4:], got.flatten(1))


def test_the_frames_units_come_with_the_weights(tmp_path):
    cfg = SFMConfig(device="cpu", **SMALL, **features(), **FRAME)
    policy = SFMPolicy(cfg, dataset_stats=pusht_stats())
    batch = {
        "observation.state": torch.rand(4, 2, 2) * 2 - 1,
        "observation.environment_state": torch.rand(4, 2, 16) * 2 - 1,
        "action": torch.rand(4, 8, 2) * 2 - 1,
    }
    loss, _ = policy.train().forward(batch)
    loss.backward()
    policy.save_pretrained(tmp_path)
    loaded = SFMPolicy.from_pretrained(tmp_path)  # no stats: the units come with the weights
    assert bool(loaded.raw_units_ready)
    assert torch.equal(
        loaded.raw_scale_observation_environment_state, policy.raw_scale_observation_environment_state
    )
    observation = {k: v for k, v in batch.items() if k != "action"}
    torch.manual_seed(3)
    first = policy.eval().predict_action_chunk(observation)
    torch.manual_seed(3)
    assert torch.equal(loaded.eval().predict_action_chunk(observation), first)


def test_object_frame_without_stats_or_its_features_is_refused():
    policy = SFMPolicy(SFMConfig(device="cpu", **SMALL, **features(), **FRAME))
    batch = {"observation.state": torch.rand(2, 2, 2), "observation.environment_state": torch.rand(2, 2, 16)}
    with pytest.raises(ValueError, match="built without its stats"):
        policy.predict_action_chunk(batch)
    with pytest.raises(ValueError, match="two distinct keypoint indices"):
        SFMConfig(device="cpu", **SMALL, object_frame=[1, 1])
    with pytest.raises(ValueError, match="two distinct keypoint indices"):
        SFMConfig(device="cpu", **SMALL, object_frame=[0])
    with pytest.raises(ValueError, match=r"train with both"):
        SFMPolicy(SFMConfig(device="cpu", **SMALL, **features(env=False), **FRAME))
    with pytest.raises(ValueError, match="give indices below 8"):
        SFMPolicy(SFMConfig(device="cpu", **SMALL, **features(), object_frame=[0, 8]))
