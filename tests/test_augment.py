"""Mirror augmentation: the reflection map, PushT's symmetry checked against gym-pusht, the
policy's mirroring of normalized batches checked through LeRobot's own normalizer, and the mirrored
and reversed images of forecasting windows."""

import numpy as np
import pytest
import torch
from lerobot_policy_sfm import SFMConfig, SFMPolicy, make_sfm_pre_post_processors
from test_policy import SMALL, features

from lerobot_sfm.augment import in_normalized_units, mirror_rows, reflection_affine, with_symmetries
from lerobot_sfm.data.pusht import MIRROR_KEYPOINT_ORDER, MIRROR_LINE, PushTRenderer

PUSHT_MIRROR = dict(mirror_line=list(MIRROR_LINE), mirror_keypoint_order=list(MIRROR_KEYPOINT_ORDER))


def test_reflection_maps_points_across_the_line_and_reorders_them():
    matrix, offset = reflection_affine((1.0, 0.0, 0.0, 2.0), 2, order=[1, 0])  # the line x = 1
    points = torch.tensor([3.0, 5.0, -1.0, 2.0])
    assert torch.allclose(matrix @ points + offset, torch.tensor([3.0, 2.0, -1.0, 5.0]))
    twice = matrix @ (matrix @ points + offset) + offset
    assert torch.allclose(twice, points)  # a reflection with a pairwise swap undoes itself


@pytest.mark.parametrize(
    "line, order, match",
    [
        ((0, 0, 1), None, r"\(px, py, dx, dy\)"),
        ((0, 0, 0, 0), None, "must not be zero"),
        ((0, 0, 1, 0), [0, 0], "permutation"),
    ],
)
def test_reflection_rejects_bad_lines_and_orders(line, order, match):
    with pytest.raises(ValueError, match=match):
        reflection_affine(line, 2, order)


def test_normalized_map_agrees_with_the_raw_one():
    matrix, offset = reflection_affine(MIRROR_LINE, 1)
    scale, shift = torch.tensor([200.0, 150.0]), torch.tensor([250.0, 270.0])
    norm_matrix, norm_offset = in_normalized_units(matrix, offset, scale, shift)
    u = torch.tensor([0.3, -0.7])
    raw_mirrored = matrix @ (scale * u + shift) + offset
    assert torch.allclose(scale * (norm_matrix @ u + norm_offset) + shift, raw_mirrored, atol=1e-4)


def test_mirror_rows_touches_only_the_chosen_rows():
    matrix, offset = reflection_affine(MIRROR_LINE, 1)
    x = torch.rand(3, 4, 2)
    out = mirror_rows(x, matrix, offset, torch.tensor([True, False, True]))
    assert torch.equal(out[1], x[1])
    assert torch.allclose(out[0], torch.stack([512 - x[0, :, 1], 512 - x[0, :, 0]], -1))


def test_pusht_mirror_is_gym_pushts_own_symmetry():
    """gym-pusht's keypoints of a block pose, reflected and reordered, are its keypoints of the
    mirrored pose; the goal T is its own mirror image."""
    renderer = PushTRenderer()
    env = renderer.env

    def keypoints(position, angle):
        env.block.angle, env.block.position = angle, list(position)
        return torch.tensor(env.get_keypoints(env._block_shapes), dtype=torch.float64).flatten()

    matrix, offset = (t.double() for t in reflection_affine(MIRROR_LINE, 8, MIRROR_KEYPOINT_ORDER))
    point_matrix, point_offset = (t.double() for t in reflection_affine(MIRROR_LINE, 1))
    rng = np.random.default_rng(0)
    for _ in range(10):
        position, angle = torch.tensor(rng.uniform(60, 450, 2)), float(rng.uniform(-np.pi, np.pi))
        mirrored_pose = point_matrix @ position + point_offset, np.pi / 2 - angle
        expected = keypoints(*mirrored_pose)
        assert torch.allclose(matrix @ keypoints(position, angle) + offset, expected, atol=1e-6)
    goal = keypoints((256.0, 256.0), np.pi / 4)
    assert torch.allclose(matrix @ goal + offset, goal, atol=1e-6)
    renderer.close()


def pusht_stats():
    rng = torch.Generator().manual_seed(0)
    stats = {}
    for key, dim in (("observation.state", 2), ("observation.environment_state", 16), ("action", 2)):
        low = torch.rand(dim, generator=rng) * 40
        stats[key] = {"min": low, "max": 480 + torch.rand(dim, generator=rng) * 30}
        stats[key] |= {"mean": torch.full((dim,), 250.0), "std": torch.full((dim,), 120.0)}
    return stats


@pytest.mark.parametrize("mode", ["MIN_MAX", "MEAN_STD"])
def test_policy_mirrors_normalized_batches_as_the_raw_scene_mirrors(mode):
    """A raw batch, normalized by LeRobot's normalizer and mirrored by the policy, unnormalizes to
    the raw batch mirrored (keypoints reordered), in the rows the coin chose."""
    mapping = {"STATE": mode, "ENV": mode, "ACTION": mode, "VISUAL": "MEAN_STD"}
    cfg = SFMConfig(
        device="cpu", **SMALL, **features(), **PUSHT_MIRROR, mirror_prob=0.5, normalization_mapping=mapping
    )
    stats = pusht_stats()
    policy = SFMPolicy(cfg, dataset_stats=stats).train()
    pre, post = make_sfm_pre_post_processors(cfg, dataset_stats=stats)
    normalize, unnormalize = pre.steps[-1], post.steps[0]
    g = torch.Generator().manual_seed(1)
    raw = {
        "observation.state": torch.rand(6, 2, 2, generator=g) * 500,
        "observation.environment_state": torch.rand(6, 2, 16, generator=g) * 500,
        "action": torch.rand(6, 8, 2, generator=g) * 500,
    }
    normalized = normalize._normalize_observation(dict(raw), inverse=False)
    normalized["action"] = normalize._normalize_action(raw["action"], inverse=False)
    torch.manual_seed(0)
    chosen = torch.rand(6) < cfg.mirror_prob  # the policy's coin, drawn from the same seed
    torch.manual_seed(0)
    mirrored, actions = policy._mirror(normalized, normalized["action"])
    back = normalize._normalize_observation(mirrored, inverse=True)
    back_actions = unnormalize._normalize_action(actions, inverse=True)
    keypoint_map = reflection_affine(MIRROR_LINE, 8, MIRROR_KEYPOINT_ORDER)
    point_map = reflection_affine(MIRROR_LINE, 1)
    assert 0 < int(chosen.sum()) < 6  # some rows mirrored, some not
    for got, key, (matrix, offset) in (
        (back["observation.state"], "observation.state", point_map),
        (back["observation.environment_state"], "observation.environment_state", keypoint_map),
        (back_actions, "action", point_map),
    ):
        expected = mirror_rows(raw[key], matrix, offset, chosen)
        assert torch.allclose(got, expected, atol=1e-2), key


def test_mirroring_happens_in_training_only_and_survives_save_and_load(tmp_path):
    cfg = SFMConfig(device="cpu", **SMALL, **features(), **PUSHT_MIRROR)
    policy = SFMPolicy(cfg, dataset_stats=pusht_stats())
    policy.save_pretrained(tmp_path)
    loaded = SFMPolicy.from_pretrained(tmp_path)  # no stats: the maps come with the weights
    assert bool(loaded.mirror_ready)
    for key in policy.mirror_keys:
        name = f"mirror_matrix_{key.replace('.', '_')}"
        assert torch.equal(getattr(loaded, name), getattr(policy, name))
    batch = {
        "observation.state": torch.rand(4, 2, 2),
        "observation.environment_state": torch.rand(4, 2, 16),
        "action": torch.rand(4, 8, 2),
    }
    calls = []
    loaded._mirror = lambda b, a: calls.append(1) or (b, a)
    loaded.eval().forward(batch)
    assert not calls
    loaded.train().forward(batch)
    assert calls


def test_mirror_without_stats_or_with_images_is_refused():
    policy = SFMPolicy(SFMConfig(device="cpu", **SMALL, **features(), **PUSHT_MIRROR)).train()
    batch = {"observation.state": torch.rand(2, 2, 2), "observation.environment_state": torch.rand(2, 2, 16)}
    with pytest.raises(ValueError, match="needs the dataset's stats"):
        policy.forward(batch | {"action": torch.rand(2, 8, 2)})
    with pytest.raises(ValueError, match="not images"):
        SFMPolicy(SFMConfig(device="cpu", **SMALL, **features(image=True), **PUSHT_MIRROR))
    with pytest.raises(ValueError, match="permutation of the environment state's 8 points"):
        SFMPolicy(
            SFMConfig(device="cpu", **SMALL, **features(), **PUSHT_MIRROR | {"mirror_keypoint_order": [0, 1]})
        )
    with pytest.raises(ValueError, match="set mirror_line too"):
        SFMConfig(device="cpu", **SMALL, mirror_keypoint_order=[1, 0])


def test_with_symmetries_adds_each_windows_mirror_image_and_reversal():
    windows = torch.randn(3, 2, 5).cumsum(-1)
    assert torch.equal(with_symmetries(windows, []), windows)
    mirrored = with_symmetries(windows, ["mirror"])
    assert mirrored.shape == (6, 2, 5) and torch.equal(mirrored[:3], windows)
    torch.testing.assert_close(mirrored[3:], torch.stack([windows[:, 0], -windows[:, 1]], 1))
    both = with_symmetries(windows, ["reverse", "mirror", "mirror"])  # a repeat adds nothing
    assert both.shape == (12, 2, 5)
    flipped = torch.stack([windows[:, 0].flip(-1), -windows[:, 1].flip(-1)], 1)
    torch.testing.assert_close(both[9:], flipped)  # the mirrored reversals
    steps = both.diff(dim=-1).norm(dim=1)  # every image walks the same step lengths
    torch.testing.assert_close(steps.sort(-1).values, steps[:3].repeat(4, 1).sort(-1).values)
    with pytest.raises(ValueError, match=r"unknown symmetries \['rotate'\]"):
        with_symmetries(windows, ["rotate"])
    with pytest.raises(ValueError, match=r"\(N, C >= 2, T\)"):
        with_symmetries(windows[:, :1], ["mirror"])
