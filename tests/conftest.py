import os
from pathlib import Path

import pytest
import torch
from hypothesis import settings

# Fuzz tests: the default profile replays the same 60 examples every run, so CI is reproducible;
# `HYPOTHESIS_PROFILE=deep pytest tests/test_reliability.py -k fuzz` searches thousands of fresh ones.
settings.register_profile("default", max_examples=60, derandomize=True)
settings.register_profile("deep", max_examples=5000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

# One thread per test process. These models are small, so a second thread buys little; and where
# anything else runs beside the suite (a second test worker, a benchmark), two OpenMP threads per
# process spin against it: the LASA fit test took 52 s on one thread and 420 s on two beside one
# training. The environment variable reaches the lerobot-train / lerobot-eval subprocesses too.
os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("SFM_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA} (set SFM_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def pusht_dataset(tmp_path_factory) -> Path:
    """PushT's first 10 episodes converted once per session (state and keypoints)."""
    from test_pusht_data import state_dataset

    return state_dataset(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session")
def sfm_checkpoint(pusht_dataset, tmp_path_factory) -> Path:
    """A tiny SFM policy trained 4 steps by lerobot-train on ``pusht_dataset`` (chunk 8, 4 actions
    per chunk, 8 atoms): its ``pretrained_model`` folder."""
    from test_policy import SMALL_CLI, run, train_cmd

    tmp = tmp_path_factory.mktemp("sfm_train")
    run(train_cmd(pusht_dataset, tmp / "train", 4, "--policy.type=sfm", *SMALL_CLI), tmp)
    return tmp / "train" / "checkpoints" / "last" / "pretrained_model"


@pytest.fixture(scope="session")
def pusht_pixels_dataset(tmp_path_factory) -> Path:
    """PushT's first 2 episodes converted once per session with rendered 96x96 frames."""
    from test_pusht_data import pixels_dataset

    return pixels_dataset(tmp_path_factory.getbasetemp())
