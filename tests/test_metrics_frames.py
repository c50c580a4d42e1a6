"""Metrics, frames and windows."""

import math

import pytest
import torch

from lerobot_sfm.data.windows import make_windows, split_tracks
from lerobot_sfm.forecast import constant_velocity
from lerobot_sfm.frames import (
    frame_scale,
    from_frame,
    from_start_displacements,
    reverse_prefixes,
    rotate_plane,
    start_displacement_scales,
    to_frame,
    to_start_displacements,
)
from lerobot_sfm.metrics import (
    ade,
    distinct_samples,
    endpoint_spread,
    fde,
    fde_ade_ratio,
    histogram_edges,
    jsd,
    min_ade,
    min_fde,
    occupancy_histogram,
)


def test_ade_fde_on_a_known_case():
    truth = torch.zeros(1, 2, 4)
    pred = torch.tensor([[[0.0, 3.0, 0.0, 3.0], [0.0, 4.0, 0.0, 4.0]]])  # errors 0, 5, 0, 5
    assert float(ade(pred, truth)) == 2.5 and float(fde(pred, truth)) == 5.0
    assert fde_ade_ratio(5.0, 2.5) == 2.0


def test_best_of_k_takes_ade_and_fde_minima_separately():
    truth = torch.zeros(1, 2, 2)
    a = torch.tensor([[0.0, 10.0], [0.0, 0.0]])  # ADE 5, FDE 10
    b = torch.tensor([[4.0, 4.0], [0.0, 0.0]])  # ADE 4, FDE 4... make FDE lower on a different sample
    c = torch.tensor([[6.0, 1.0], [0.0, 0.0]])  # ADE 3.5, FDE 1
    samples = torch.stack([a, b, c])[None]
    assert float(min_ade(samples, truth)) == 3.5 and float(min_fde(samples, truth)) == 1.0
    b2 = torch.tensor([[1.0, 5.0], [0.0, 0.0]])  # ADE 3, FDE 5: the minima now come from different samples
    samples = torch.stack([a, b2, c])[None]
    assert float(min_ade(samples, truth)) == 3.0 and float(min_fde(samples, truth)) == 1.0


def test_distinct_samples_counts_each_repeat_once():
    base = torch.rand(2, 3, 2, 5) + 10.0 * torch.arange(3.0)[None, :, None, None]  # paths >= 9 apart
    row0 = torch.stack([base[0, 0], base[0, 1], base[0, 0] + 1e-6, base[0, 1], base[0, 2]])  # 2 repeats
    row1 = torch.stack([base[1, 0], base[1, 0], base[1, 0], base[1, 0], base[1, 0] + 0.1])  # 3 repeats
    assert distinct_samples(torch.stack([row0, row1])).tolist() == [3, 2]
    assert distinct_samples(torch.stack([row0, row1]), tol=1.0).tolist() == [3, 1]


def test_endpoint_spread_is_the_mean_distance_of_the_final_positions_from_their_centroid():
    paths = torch.zeros(2, 4, 2, 3)
    paths[0, :, :, -1] = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # a unit ring
    paths[1, :, :, :-1] = torch.randn(4, 2, 2)  # apart before the horizon, one point at it
    torch.testing.assert_close(endpoint_spread(paths), torch.tensor([1.0, 0.0]))
    torch.testing.assert_close(endpoint_spread(3.0 * paths + 5.0), torch.tensor([3.0, 0.0]))  # metres scale


def test_jsd_is_zero_for_equal_and_ln2_for_disjoint_histograms():
    x = torch.randn(20, 2, 10).cumsum(-1)
    valid = torch.ones(20, 10, dtype=torch.bool)
    edges = histogram_edges(x, valid, bins=8)
    h = occupancy_histogram(x, valid, edges)
    assert jsd(h, h) == pytest.approx(0.0, abs=1e-12)
    p, q = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
    assert jsd(p, q) == pytest.approx(math.log(2))


@pytest.mark.parametrize("frame", ["position", "displacement"])
def test_frames_round_trip(frame):
    x = torch.randn(3, 2, 20).cumsum(-1)
    scale = frame_scale(x, 7, frame)
    y, valid = to_frame(x, 7, frame, scale)
    back = from_frame(y, x[..., 7], 7, frame, scale)
    torch.testing.assert_close(back, x, rtol=1e-5, atol=1e-4)
    assert valid[:, 0].all() == (frame == "position")


@pytest.mark.parametrize("frame", ["position", "displacement"])
def test_rotating_the_model_frame_turns_the_physical_window_about_its_anchor(frame):
    x = torch.randn(3, 3, 20).cumsum(-1)
    angle = torch.tensor([0.0, math.pi / 2, 2.0])
    y, _ = to_frame(x, 7, frame, 2.0)
    turned = from_frame(rotate_plane(y, angle), x[..., 7], 7, frame, 2.0)
    rel = x - x[..., 7:8]
    c, s = angle.cos()[:, None], angle.sin()[:, None]
    expected = torch.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
    torch.testing.assert_close(turned, expected + x[..., 7:8], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(turned[1, 0] - x[1, 0, 7], -(x[1, 1] - x[1, 1, 7]))  # a quarter turn: x' = -y


def test_start_displacements_round_trip_padded_trajectories_with_a_scale_each():
    x = torch.randn(4, 2, 15).cumsum(-1) + torch.tensor([40.0, -20.0])[:, None]
    valid = torch.ones(4, 15, dtype=torch.bool)
    valid[1, 9:] = False  # a shorter trajectory, zero-padded
    x = x * valid[:, None]
    origin = torch.tensor([1.0, 2.0])
    scales = start_displacement_scales(x, valid, origin)
    y = to_start_displacements(x, valid, origin, scales)
    assert torch.equal(y[1, :, 9:], torch.zeros(2, 6)), "padding stays empty"
    starts, steps = y[:, :, 0], y.permute(0, 2, 1)[:, 1:][valid[:, 1:]]
    assert starts.pow(2).mean().sqrt() == pytest.approx(1.0, rel=1e-5)  # each part is O(1)
    assert steps.pow(2).mean().sqrt() == pytest.approx(1.0, rel=1e-5)
    back = from_start_displacements(y, origin, scales)
    torch.testing.assert_close(back * valid[:, None], x, rtol=1e-5, atol=1e-4)
    # a step nobody composes (zero motion) stands still instead of jumping to the origin
    y[0, :, 5] = 0
    held = from_start_displacements(y, origin, scales)
    torch.testing.assert_close(held[0, :, 5], held[0, :, 4])


def test_reverse_prefixes_reverses_each_length_and_undoes_itself():
    x = torch.arange(12.0).reshape(2, 1, 6)
    lengths = torch.tensor([6, 4])
    flipped = reverse_prefixes(x, lengths)
    assert flipped[0, 0].tolist() == [5.0, 4.0, 3.0, 2.0, 1.0, 0.0]
    assert flipped[1, 0].tolist() == [9.0, 8.0, 7.0, 6.0, 10.0, 11.0], "padding stays where it is"
    assert torch.equal(reverse_prefixes(flipped, lengths), x)


def test_constant_velocity_extends_the_last_step():
    obs = torch.tensor([[[0.0, 1.0, 2.0], [0.0, 0.0, 1.0]]])
    assert torch.equal(constant_velocity(obs, 2), torch.tensor([[[3.0, 4.0], [2.0, 3.0]]]))


def test_windows_respect_contiguity_and_splits_cover_every_track():
    track = torch.arange(10.0)[None]
    times = torch.tensor([0, 10, 20, 30, 40, 60, 70, 80, 90, 100.0])  # a gap between 40 and 60
    w, owner = make_windows([track], 3, 1, times=[times], time_step=10)
    assert w.shape == (6, 1, 3) and (owner == 0).all()  # the two windows across the gap are dropped
    parts = split_tracks(10, (0.8, 0.1, 0.1), seed=0)
    assert sorted(torch.cat(parts).tolist()) == list(range(10)) and [len(p) for p in parts] == [8, 1, 1]
    with pytest.raises(ValueError, match="no track has"):
        make_windows([track], 30)
