"""PushT zarr -> LeRobotDataset conversion: features, shapes, and keypoints equal to gym-pusht's."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
ZARR = (
    Path(os.environ.get("SFM_SHARED_DATA", REPO.parent / "shared" / "data"))
    / "pusht"
    / "pusht_cchi_v7_replay.zarr"
)
REPO_ID = "local/pusht_sfm_test"
EPISODES = 10


def hf_env(tmp: Path) -> dict[str, str]:
    """A subprocess environment that never reaches the Hub and keeps caches under ``tmp``."""
    return {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_LEROBOT_HOME": str(tmp / "hf_lerobot"),
        "HF_HOME": str(tmp / "hf_home"),
        "WANDB_MODE": "disabled",
    }


def convert(root: Path, episodes: int, *flags: str) -> Path:
    """Run scripts/convert_pusht.py into ``root`` unless a finished conversion is already there."""
    if (root / "meta" / "info.json").is_file():
        return root
    cmd = [sys.executable, str(REPO / "scripts" / "convert_pusht.py"), "--root", str(root)]
    cmd += ["--repo-id", REPO_ID, "--episodes", str(episodes), *flags]
    out = subprocess.run(cmd, env=hf_env(root.parent), capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return root


def state_dataset(base: Path) -> Path:
    """The first 10 PushT episodes as a state-only LeRobotDataset under ``base`` (converted once)."""
    if not ZARR.exists():
        pytest.skip(f"PushT zarr not found at {ZARR} (set SFM_SHARED_DATA)")
    return convert(base / "pusht10", EPISODES)


def pixels_dataset(base: Path) -> Path:
    """The first 2 episodes with rendered frames and no keypoints (what a pixel policy sees)."""
    if not ZARR.exists():
        pytest.skip(f"PushT zarr not found at {ZARR} (set SFM_SHARED_DATA)")
    return convert(base / "pusht2_pixels", 2, "--images", "--no-keypoints")


def test_reader_splits_episodes():
    if not ZARR.exists():
        pytest.skip("PushT zarr not found")
    from lerobot_sfm.data.pusht import read_pusht_zarr

    replay = read_pusht_zarr(ZARR)
    assert (
        replay.num_episodes == 206 and replay.state.shape == (25650, 5) and replay.action.shape == (25650, 2)
    )
    assert replay.episode(0) == slice(0, int(replay.episode_ends[0]))
    with pytest.raises(IndexError, match="206 episodes"):
        replay.episode(206)


def test_reader_names_a_missing_file(tmp_path):
    from lerobot_sfm.data.pusht import read_pusht_zarr

    with pytest.raises(FileNotFoundError, match="SFM_SHARED_DATA"):
        read_pusht_zarr(tmp_path / "nope.zarr")


def test_converted_features_and_shapes(pusht_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_sfm.data.pusht import read_pusht_zarr

    ds = LeRobotDataset(REPO_ID, root=pusht_dataset)
    replay = read_pusht_zarr(ZARR)
    assert ds.meta.fps == 10 and ds.num_episodes == EPISODES
    assert ds.num_frames == int(replay.episode_ends[EPISODES - 1])
    assert ds.features["observation.state"]["shape"] == (2,)
    assert ds.features["observation.environment_state"]["shape"] == (16,)
    assert ds.features["action"]["shape"] == (2,)
    assert "observation.image" not in ds.features
    frame = ds[5]
    assert frame["observation.state"].shape == (2,) and frame["action"].shape == (2,)
    np.testing.assert_allclose(frame["observation.state"].numpy(), replay.state[5, :2], atol=1e-4)
    np.testing.assert_allclose(frame["action"].numpy(), replay.action[5], atol=1e-4)
    assert frame["task"].startswith("Push the T")
    last = ds[ds.num_frames - 1]
    assert int(last["episode_index"]) == EPISODES - 1


def test_keypoints_equal_gym_pusht_observation(pusht_dataset):
    """``observation.environment_state`` is what gym-pusht's env gives when reset to the same state."""
    import gym_pusht.envs.pusht as pusht
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_sfm.data.pusht import read_pusht_zarr

    ds = LeRobotDataset(REPO_ID, root=pusht_dataset)
    replay = read_pusht_zarr(ZARR)
    env = pusht.PushTEnv(obs_type="environment_state_agent_pos")
    for i in np.linspace(0, ds.num_frames - 1, 25).astype(int):
        obs, _ = env.reset(options={"reset_to_state": replay.state[i]})
        frame = ds[int(i)]
        np.testing.assert_allclose(
            frame["observation.environment_state"].numpy(), obs["environment_state"], atol=1e-3
        )
        np.testing.assert_allclose(frame["observation.state"].numpy(), obs["agent_pos"], atol=1e-3)


def test_images_match_gym_pusht_frame(pusht_pixels_dataset):
    """``--images`` renders the 96x96 frame gym-pusht observes (up to antialiasing at contacts)."""
    import gym_pusht.envs.pusht as pusht
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_sfm.data.pusht import read_pusht_zarr

    ds = LeRobotDataset(REPO_ID, root=pusht_pixels_dataset)
    assert ds.features["observation.image"]["shape"] == (96, 96, 3)
    assert "observation.environment_state" not in ds.features, "--no-keypoints drops them"
    image = ds[3]["observation.image"]
    assert image.shape == (3, 96, 96) and 0.0 <= float(image.min()) and float(image.max()) <= 1.0
    env = pusht.PushTEnv(obs_type="pixels_agent_pos")
    obs, _ = env.reset(options={"reset_to_state": read_pusht_zarr(ZARR).state[3]})
    ours = (image.permute(1, 2, 0).numpy() * 255).round().astype(int)
    assert np.mean(np.abs(ours - obs["pixels"].astype(int)) > 2) < 0.01


def test_convert_refuses_an_existing_root(tmp_path):
    (tmp_path / "taken").mkdir()
    cmd = [
        sys.executable,
        str(REPO / "scripts" / "convert_pusht.py"),
        "--root",
        str(tmp_path / "taken"),
        "--episodes",
        "1",
    ]
    out = subprocess.run(cmd, env=hf_env(tmp_path), capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "already exists" in out.stderr
