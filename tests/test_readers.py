"""Readers of the real data sets: ETH/UCY, RLDS (Bridge), 3DMoTraj layout / EuRoC, LeRobot features."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_sfm.data.eth_ucy import (
    SCENES,
    TEST_WINDOWS,
    TEST_WINDOWS_SOCIAL_GAN,
    AgentTracks,
    eth_ucy_windows,
    neighbour_prefixes,
    read_eth_ucy,
    read_track_file,
    tracks_to_windows,
)
from lerobot_sfm.data.lerobot_features import load_lerobot_tracks
from lerobot_sfm.data.motraj3d import (
    euroc_to_motraj3d,
    motraj3d_windows,
    read_motraj3d,
    write_motraj3d,
)
from lerobot_sfm.data.rlds import (
    _crc32c_py,
    crc32c,
    iter_tfrecord,
    masked_crc32c,
    parse_example,
    read_rlds_episodes,
    rlds_tracks,
)

BRIDGE = "bridge_debug/bridge_dataset/1.0.0"


# --------------------------------------------------------------------------- ETH/UCY


def test_eth_ucy_test_window_counts(shared_data):
    root = shared_data / "eth_ucy"
    for scene in SCENES:
        windows, owner = eth_ucy_windows(scene, "test", root)
        assert windows.shape == (TEST_WINDOWS[scene], 2, 20), scene
        assert len(owner) == len(windows)
        sgan, _ = eth_ucy_windows(scene, "test", root, social_gan=True)
        assert len(sgan) == TEST_WINDOWS_SOCIAL_GAN[scene], scene
    assert torch.isfinite(windows).all()


def test_eth_ucy_tracks_have_frame_ids(shared_data):
    tracks = read_eth_ucy("eth", "test", shared_data / "eth_ucy")
    assert len(tracks) == len(tracks.frames) == len(tracks.agent_ids)
    for track, frames in zip(tracks.tracks, tracks.frames, strict=True):
        assert track.shape == (2, len(frames))
        assert (frames.diff() > 0).all()
        assert (frames % 10 == 0).all()


def test_neighbour_prefixes_are_the_nearest_agents_of_the_same_file(shared_data, tmp_path):
    """Three walkers in one file, one in another: each window's neighbours, nearest first, NaN where
    absent; the other file's walker is never a neighbour."""
    rows = []
    for f in range(0, 60, 10):  # agent 1 at x = 0, agent 2 at x = 1 (from frame 20), agent 3 at x = 5
        rows += [(f, 1, 0.0, f / 100), (f, 3, 5.0, 0.0)]
        if f >= 20:
            rows.append((f, 2, 1.0, 0.0))
    (tmp_path / "a.txt").write_text("".join(f"{f}\t{a}\t{x}\t{y}\n" for f, a, x, y in rows))
    (tmp_path / "b.txt").write_text("".join(f"{f}\t1\t0.5\t0.0\n" for f in range(0, 60, 10)))
    tracks = AgentTracks()
    for name in ("a.txt", "b.txt"):
        tracks.extend(read_track_file(tmp_path / name, 2))
    windows, owner = tracks_to_windows(tracks, 4, 1, 10)
    nb = neighbour_prefixes(tracks, 4, 2, 3, 1, 10)
    assert nb.shape == (len(windows), 3, 2, 2)
    for w in range(len(windows)):
        track = int(owner[w])
        at = nb[w, :, 0, -1]  # the neighbours' x at the window's last observed frame
        if tracks.files[track].endswith("b.txt"):
            assert nb[w].isnan().all()  # alone in its file
            continue
        start = float(tracks.frames[track][0]) + 10 * int((owner[:w] == track).sum())
        me = float(windows[w, 0, 1])
        present = at[~at.isnan()]
        assert (present.sub(me).abs().diff() >= 0).all(), "nearest first"
        expected = {0.0: [1.0, 5.0], 1.0: [0.0, 5.0], 5.0: [1.0, 0.0]}[me]
        if start + 10 < 20:  # agent 2 has not come yet at the anchor
            expected = [x for x in expected if x != 1.0]
        assert present.tolist() == expected
        assert nb[w, len(expected) :].isnan().all()
        if me != 1.0 and start < 20 <= start + 10:  # agent 2 arrives at the anchor: absent before it
            assert nb[w, 0, :, 0].isnan().all() and not nb[w, 0, :, 1].isnan().any()
    real = read_eth_ucy("eth", "test", shared_data / "eth_ucy")
    assert neighbour_prefixes(real, 20, 8, 4, 1, 10).shape == (TEST_WINDOWS["eth"], 4, 2, 8)


# --------------------------------------------------------------------------- RLDS


def test_rlds_bridge_episodes(shared_data):
    episodes = read_rlds_episodes(shared_data / BRIDGE, "train")
    assert len(episodes) == 25
    for ep in episodes:
        state = ep["steps/observation/state"]
        assert state.shape == (10, 7) and state.dtype == np.float32
        assert np.isfinite(state).all()
        assert np.abs(state[:, :3]).max() < 1.0  # WidowX workspace, metres
        assert np.abs(state[:, 3:6]).max() <= np.pi + 1e-4  # roll, pitch, yaw
        assert 0.0 <= state[:, 6].min() and state[:, 6].max() <= 1.1  # gripper opening
        assert ep["steps/action"].shape == (10, 7)
        # the debug shard keeps the first 10 steps of each episode: is_first set, is_last never
        assert ep["steps/is_first"].tolist() == [True] + [False] * 9
        text = ep["steps/language_instruction"]
        assert len(text) == 10 and all(isinstance(s, str) for s in text)
        assert isinstance(ep["episode_metadata/file_path"], str)
    assert any(ep["steps/language_instruction"][0] for ep in episodes)
    tracks = rlds_tracks(shared_data / BRIDGE)
    assert len(tracks) == 25 and tracks[0].shape == (7, 10)


def test_crc32c_check_value():
    assert crc32c(b"123456789") == _crc32c_py(b"123456789") == 0xE3069283


def test_tfrecord_crc_catches_a_corrupted_byte(shared_data, tmp_path):
    src = next((shared_data / BRIDGE).glob("*-train.tfrecord*"))
    raw = bytearray(src.read_bytes())
    assert masked_crc32c(bytes(raw[:8])) == int.from_bytes(raw[8:12], "little")
    raw[100] ^= 0x01  # inside the first record's data
    bad = tmp_path / "bad.tfrecord"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="CRC"):
        list(iter_tfrecord(bad))
    raw = bytearray(src.read_bytes())
    raw[2] ^= 0x01  # the first record's length
    bad.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="CRC"):
        list(iter_tfrecord(bad))


def _varint(x: int) -> bytes:
    x &= (1 << 64) - 1
    out = bytearray()
    while True:
        b, x = x & 0x7F, x >> 7
        out.append(b | (0x80 if x else 0))
        if not x:
            return bytes(out)


def _ld(number: int, payload: bytes) -> bytes:  # a length-delimited field
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def test_example_wire_format_packed_and_unpacked():
    floats = np.array([1.5, -2.25], dtype="<f4")
    features = [
        ("b", _ld(1, _ld(1, b"hello") + _ld(1, b""))),
        ("f_packed", _ld(2, _ld(1, floats.tobytes()))),
        ("f_plain", _ld(2, b"".join(_varint(1 << 3 | 5) + v.tobytes() for v in floats))),
        ("i_packed", _ld(3, _ld(1, _varint(-3) + _varint(7)))),
        ("i_plain", _ld(3, _varint(1 << 3 | 0) + _varint(-3) + _varint(1 << 3 | 0) + _varint(7))),
        ("empty", b""),
    ]
    entries = b"".join(_ld(1, _ld(1, k.encode()) + _ld(2, v)) for k, v in features)
    example = parse_example(_ld(1, entries))
    assert example["b"] == [b"hello", b""]
    np.testing.assert_array_equal(example["f_packed"], floats)
    np.testing.assert_array_equal(example["f_plain"], floats)
    assert example["i_packed"].tolist() == [-3, 7] and example["i_plain"].tolist() == [-3, 7]
    assert example["empty"].size == 0


# --------------------------------------------------------------------------- 3DMoTraj / EuRoC


def test_motraj3d_round_trip(tmp_path):
    g = torch.Generator().manual_seed(0)
    splits = {}
    for k, split in enumerate(("train", "val", "test")):
        tracks = AgentTracks()
        for agent in range(3):
            n = 22 + agent
            start = 5 * agent + k
            tracks.tracks.append(torch.randn(3, n, generator=g).round(decimals=4))
            tracks.frames.append(torch.arange(start, start + n, dtype=torch.float64))
            tracks.agent_ids.append(agent + 1)
            tracks.files.append("")
        splits[split] = tracks
    write_motraj3d(tmp_path, "toy", splits)
    line = (tmp_path / "toy" / "test" / "toy.txt").read_text().splitlines()[0].split("\t")
    assert len(line) == 5
    for split, written in splits.items():
        read = read_motraj3d(tmp_path, "toy", split)
        assert read.agent_ids == written.agent_ids
        for a, b, fa, fb in zip(read.tracks, written.tracks, read.frames, written.frames, strict=True):
            torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
            assert torch.equal(fa, fb)
    windows, owner = motraj3d_windows(tmp_path, "toy", "test")
    assert windows.shape == (3 + 4 + 5, 3, 20)
    assert owner.tolist() == [0] * 3 + [1] * 4 + [2] * 5


def test_euroc_conversion(shared_data, tmp_path):
    csv = shared_data / "euroc" / "V102_groundtruth.csv"
    sizes = euroc_to_motraj3d(csv, tmp_path, "euroc_v102", hz=2.0, fragment_length=28, seed=0)
    assert sum(sizes.values()) == 6 and max(sizes.values()) - min(sizes.values()) <= 1
    raw = np.loadtxt(csv, delimiter=",", comments="#")
    t0 = raw[0, 0]
    total = 0
    for split in ("train", "val", "test"):
        tracks = read_motraj3d(tmp_path, "euroc_v102", split)
        assert len(tracks) == sizes[split]
        for track, frames in zip(tracks.tracks, tracks.frames, strict=True):
            assert track.shape == (3, 28) and (frames.diff() == 1).all()
            # frame k is the flight at k / 2 s: compare with the 200 Hz row nearest that time
            k = int(frames[0])
            row = np.argmin(np.abs((raw[:, 0] - t0) * 1e-9 - k / 2.0))
            np.testing.assert_allclose(track[:, 0].numpy(), raw[row, 1:4], atol=1e-3)
            step = track.diff(dim=1).norm(dim=0)
            assert step.max() < 2.0  # a drone moves well under 4 m/s here
        windows, _ = motraj3d_windows(tmp_path, "euroc_v102", split, frame_step=1)
        assert windows.shape[1:] == (3, 20)
        total += len(windows)
    assert total == 6 * 9
    again = euroc_to_motraj3d(csv, tmp_path / "again", "euroc_v102", seed=0)
    assert again == sizes and read_motraj3d(tmp_path / "again", "euroc_v102", "test").agent_ids == (
        read_motraj3d(tmp_path, "euroc_v102", "test").agent_ids
    )


# --------------------------------------------------------------------------- LeRobot


def test_lerobot_so101_state(shared_data):
    tracks = load_lerobot_tracks(shared_data / "lerobot_v3_so101", "observation.state")
    assert len(tracks) == 4 and tracks.episode_index == [0, 1, 2, 3]
    assert tracks.num_frames == 1492
    assert all(t.shape[0] == 6 and torch.isfinite(t).all() for t in tracks.tracks)
    assert tracks.names is not None and len(tracks.names) == 6 and tracks.fps == 30
    action = load_lerobot_tracks(shared_data / "lerobot_v3_so101", "action", episodes=[2])
    assert action.episode_index == [2] and action.tracks[0].shape == (6, tracks.tracks[2].shape[1])


def test_lerobot_so101_missing_video(shared_data):
    with pytest.raises(ValueError, match="videos missing") as err:
        load_lerobot_tracks(shared_data / "lerobot_v3_so101", "observation.images.front")
    assert "file-000.mp4" in str(err.value)
    with pytest.raises(KeyError, match="observation.state"):
        load_lerobot_tracks(shared_data / "lerobot_v3_so101", "no.such.feature")
