"""scripts/bench_pusht.py --smoke: train, evaluate and time sfm and act end to end, table and JSON."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_bench_generation import assert_records_its_environment, script
from test_pusht_data import REPO_ID, hf_env, state_dataset

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_smoke_writes_table_and_json(tmp_path_factory, tmp_path):
    dataset = state_dataset(tmp_path_factory.getbasetemp())
    out = tmp_path / "b1"
    cmd = [sys.executable, str(REPO / "scripts" / "bench_pusht.py"), "--smoke", "--out", str(out)]
    cmd += ["--dataset-root", str(dataset), "--repo-id", REPO_ID, "--policies", "sfm", "act"]
    proc = subprocess.run(cmd, env=hf_env(tmp_path), capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]

    result = json.loads((out / "results.json").read_text())
    assert result["protocol"]["smoke"] and result["protocol"]["steps"] == 2
    assert "--seed=1000" in result["protocol"]["train_flags"], "B1's seed by default"
    assert "--policy.energy_tau=0.1" in result["protocol"]["policy_flags"]["sfm"], (
        "sfm flags from configs/pusht_sfm.json"
    )
    assert_records_its_environment(result["protocol"])
    rows = {r["policy"]: r for r in result["results"]}
    assert set(rows) == {"sfm", "act"}
    for r in rows.values():
        assert 0.0 <= r["avg_max_reward"] <= 1.0 and 0.0 <= r["pc_success"] <= 100.0 and r["n_episodes"] == 1
        assert r["train_time_s"] > 0 and r["predict_action_chunk_ms"] > 0 and r["select_action_ms"] > 0
        assert Path(r["eval_info"]).is_file()
        # one episode: its best is the mean, and there is no spread to give
        assert r["best_episode_max_reward"] == pytest.approx(r["avg_max_reward"])
        assert r["avg_max_reward_se"] is None
    ckpt = Path(rows["sfm"]["checkpoint"])
    assert (ckpt / "primitive_library" / "library.safetensors").is_file() and (ckpt / "README.md").is_file()

    md = (out / "results.md").read_text()
    assert md.startswith(
        "| policy | avg_max_reward (± s.e.) | best episode | pc_success | train time (threads) "
    )
    assert "| sfm |" in md and "| act |" in md and "n/a (diffusion not run)" in md
    assert md.strip() in proc.stdout

    # a second run refuses to overwrite finished training unless told
    again = subprocess.run(cmd, env=hf_env(tmp_path), capture_output=True, text=True, timeout=120, cwd=REPO)
    assert again.returncode != 0 and "--reuse" in again.stderr

    # --reuse keeps both the training and the evaluation of a finished run, and composes the same table
    reused = subprocess.run(
        [*cmd, "--reuse"], env=hf_env(tmp_path), capture_output=True, text=True, timeout=300, cwd=REPO
    )
    assert reused.returncode == 0, reused.stderr[-3000:]
    assert "[sfm] reusing the evaluation" in reused.stdout and "[act] reusing" in reused.stdout
    again_rows = {r["policy"]: r for r in json.loads((out / "results.json").read_text())["results"]}
    assert again_rows["sfm"]["avg_max_reward"] == rows["sfm"]["avg_max_reward"]

    # B7 on the same checkpoints: latency, ODE steps (one closed-loop episode at 1 step), throughput
    b7 = tmp_path / "b7"
    speed = [sys.executable, str(REPO / "scripts" / "bench_speed.py"), "--smoke", "--b1", str(out)]
    speed += ["--out", str(b7), "--dataset-root", str(dataset), "--repo-id", REPO_ID]
    speed += ["--eval-episodes", "1", "--eval-steps", "1"]
    proc = subprocess.run(speed, env=hf_env(tmp_path), capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    b7_result = json.loads((b7 / "results.json").read_text())
    assert_records_its_environment(b7_result["protocol"])
    assert [r["policy"] for r in b7_result["latency"]] == ["sfm", "act"]
    assert [r["steps"] for r in b7_result["ode_steps"]] == [1, 2, 4, 10]
    assert b7_result["ode_steps"][-1]["l2_to_10_steps"] == 0.0, (
        "10 steps from the same noise is the reference"
    )
    assert all(r["velocity_forward_ms"] > 0 and r["l2_to_recorded"] >= 0 for r in b7_result["ode_steps"])
    assert set(b7_result["closed_loop"]) == {"1"} and 0 <= b7_result["closed_loop"]["1"]["pc_success"] <= 100
    assert [r["policy"] for r in b7_result["training"]] == ["sfm", "act"]
    assert all(r["samples_per_s"] > 0 and r["data_s_per_batch"] > 0 for r in b7_result["training"])
    profile = b7_result["training"][0]["profile"]
    assert len(profile) == 12 and all(0 < p["share"] <= 1 for p in profile)
    assert profile == sorted(profile, key=lambda p: -p["share"]) and "| operator | share |" in proc.stdout
    assert "| steps | predict_action_chunk ms" in (b7 / "results.md").read_text()


@pytest.mark.slow
def test_bench_resumes_a_killed_training_from_its_last_checkpoint(tmp_path_factory, tmp_path):
    dataset = state_dataset(tmp_path_factory.getbasetemp())
    out = tmp_path / "b1"
    cmd = [sys.executable, str(REPO / "scripts" / "bench_pusht.py"), "--smoke", "--out", str(out)]
    cmd += ["--dataset-root", str(dataset), "--repo-id", REPO_ID, "--policies", "sfm"]
    cmd += ["--steps", "4", "--save-freq", "2", "--threads", "1", "--train-seed", "5"]
    first = subprocess.run(cmd, env=hf_env(tmp_path), capture_output=True, text=True, timeout=300, cwd=REPO)
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-4000:]
    assert "--seed=5" in json.loads((out / "results.json").read_text())["protocol"]["train_flags"]

    # leave what a kill just after the step-2 checkpoint leaves: 'last' at 2, no record, the segment open
    policy_dir = out / "sfm"
    checkpoints = policy_dir / "train" / "checkpoints"
    shutil.rmtree(checkpoints / "000004")
    (checkpoints / "last").unlink()
    (checkpoints / "last").symlink_to("000002")
    (policy_dir / "train_time.json").unlink()
    segments_path = policy_dir / "train_segments.json"
    segments = json.loads(segments_path.read_text())
    del segments[-1]["seconds"]
    segments_path.write_text(json.dumps(segments))

    resumed = subprocess.run(
        [*cmd, "--reuse"], env=hf_env(tmp_path), capture_output=True, text=True, timeout=300, cwd=REPO
    )
    assert resumed.returncode == 0, resumed.stdout[-2000:] + resumed.stderr[-4000:]
    assert "[sfm] resuming at step 2 of 4" in resumed.stdout
    state = json.loads((checkpoints / "last" / "training_state" / "training_step.json").read_text())
    assert state["step"] == 4
    train_config = json.loads((checkpoints / "last" / "pretrained_model" / "train_config.json").read_text())
    assert train_config["seed"] == 5, "--train-seed reaches lerobot-train, and the resumed run keeps it"
    segments = json.loads(segments_path.read_text())
    assert [seg["start_step"] for seg in segments] == [0, 2] and segments[0]["interrupted"]
    assert segments[0]["seconds"] >= 0 and segments[1]["seconds"] > 0
    record = json.loads((policy_dir / "train_time.json").read_text())
    assert record["segments"] == 2 and record["threads"] == "1"
    assert record["train_time_s"] == pytest.approx(segments[0]["seconds"] + segments[1]["seconds"])
    assert "lerobot-train --config_path=" in (policy_dir / "train.log").read_text(), "log appended"


def test_table_gives_each_mean_with_its_standard_error_and_the_best_episode(tmp_path):
    bench = script("bench_pusht")
    info = tmp_path / "eval_info.json"
    rewards = [0.2, 0.4, 0.9]
    metrics = {"max_rewards": rewards, "sum_rewards": [1.0, 2.0, 3.0]}
    overall = {"avg_max_reward": 0.5, "pc_success": 0.0, "n_episodes": 3}
    info.write_text(json.dumps({"per_task": [{"task_id": 0, "metrics": metrics}], "overall": overall}))
    row = bench.eval_row(info, seconds=1.0)
    # sample standard deviation of (0.2, 0.4, 0.9) is 0.3606; over sqrt(3) episodes, 0.2082
    assert row["avg_max_reward_se"] == pytest.approx(0.20817, abs=1e-4)
    assert row["best_episode_max_reward"] == 0.9
    row |= {"policy": "sfm", "train_time_s": 60.0, "predict_action_chunk_ms": 1.0, "select_action_ms": 0.5}
    line = bench.table([row]).splitlines()[-1]
    assert line.startswith("| sfm | 0.500 ± 0.208 | 0.900 | 0.0 % |"), line
    # the same columns for any finished evaluation, by folder or by file
    listed = script("summarize_evals").summary([tmp_path, info]).splitlines()
    assert listed[2] == f"| {tmp_path} | 0.500 ± 0.208 | 0.900 | 0.0 % | 3 |", listed
    assert listed[3].startswith(f"| {info} | 0.500 ± 0.208 |")
    with pytest.raises(SystemExit, match="lerobot-eval --output_dir"):
        script("summarize_evals").summary([tmp_path / "missing"])
    log = tmp_path / "eval.log"  # what a glob over a runs folder also picks up
    log.write_text("INFO lerobot-eval started\n")
    with pytest.raises(SystemExit, match="eval.log is not a lerobot-eval eval_info.json"):
        script("summarize_evals").summary([log])


def write_video(path: Path, colours: list[int], size: int = 32) -> None:
    """An mp4 of flat grey frames, one per value in ``colours``."""
    import av
    import numpy as np

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=10)
        stream.width = stream.height = size
        stream.pix_fmt = "yuv420p"
        for c in colours:
            frame = av.VideoFrame.from_ndarray(np.full((size, size, 3), c, np.uint8), format="rgb24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def test_episode_strip_lays_evenly_spaced_frames_side_by_side(tmp_path):
    """Each row holds the first, last and evenly spaced frames between, in order, under its label;
    a missing video, a broken one and a label count that does not match are named errors."""
    import numpy as np

    strips = script("episode_strip")
    video = tmp_path / "eval_episode_0.mp4"
    write_video(video, [0, 25, 50, 75, 100, 125, 150, 175, 200, 250])
    picture = np.asarray(strips.filmstrips([video, video], ["a", "b"], count=4, scale=1.0))
    band = 18
    assert picture.shape == (2 * (32 + band), 4 * 32, 3)
    # frames 0, 3, 6, 9 of 10: grey levels 0, 75, 150, 250 (up to the codec's rounding)
    middles = [int(picture[band + 16, 32 * i + 16].mean()) for i in range(4)]
    assert np.allclose(middles, [0, 75, 150, 250], atol=6), middles
    assert (picture[:band] != 255).any(), "the label is drawn"
    with pytest.raises(FileNotFoundError, match="lerobot-eval writes them"):
        strips.read_frames(tmp_path / "missing.mp4")
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"not a video")
    with pytest.raises(ValueError, match="not a readable video"):
        strips.read_frames(broken)
    with pytest.raises(ValueError, match="one label per video"):
        strips.filmstrips([video], ["a", "b"], count=4, scale=1.0)


@pytest.mark.slow
def test_chunk_errors_measure_the_policys_chunks_against_the_demonstrations(sfm_checkpoint, pusht_dataset):
    """scripts/chunk_errors.py on a lerobot-train checkpoint: every row, and one checked by hand."""
    import numpy as np
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    chunk_errors = script("chunk_errors")
    argv = ["--policy-path", str(sfm_checkpoint), "--root", str(pusht_dataset), "--repo-id", REPO_ID]
    rows = chunk_errors.main(
        [*argv, "--frames", "32", "--neighbours", "64", "--set", "sample_temperature=0,chunk_candidates=2"]
    )
    assert [r["chunk"] for r in rows] == [
        "hold the current state",
        "constant velocity",
        "the atoms' composition of the demonstrated chunk",
        "sampled chunk (checkpoint's settings)",
        "sampled chunk (sample_temperature=0.0, chunk_candidates=2)",
        "sampled chunk, another frame's observation as context",
        "sampled chunk, no observation: the null context, guidance 0",
        "the demonstrated chunk of the nearest observation in another episode",
    ]
    assert all(np.isfinite(v) and v >= 0 for r in rows for k, v in r.items() if k != "chunk")
    # holding the state at step 0, by hand: the first action against the last observed state, both
    # min/max-normalized to [-1, 1] with the dataset's stats (the policy's normalization of both)
    ds = LeRobotDataset(REPO_ID, root=pusht_dataset)
    picks = np.random.default_rng(0).choice(len(ds), 32, replace=False)
    lo, hi = (torch.as_tensor(ds.meta.stats["action"][k]) for k in ("min", "max"))
    slo, shi = (torch.as_tensor(ds.meta.stats["observation.state"][k]) for k in ("min", "max"))
    gaps = [
        ((ds[int(i)]["action"] - lo) / (hi - lo) - (ds[int(i)]["observation.state"] - slo) / (shi - slo)) * 2
        for i in picks
    ]
    expected = float(torch.stack(gaps).pow(2).sum(-1).mean())
    assert rows[0]["step 0"] == pytest.approx(expected, rel=1e-4)

    # the nearest observation's chunk at step 0, by hand: the 64 frames drawn after the 32, the
    # context of two normalized steps of state and keypoints, never a frame of the same episode
    rng = np.random.default_rng(0)
    picks, pool = rng.choice(len(ds), 32, replace=False), rng.choice(len(ds), 64, replace=False)
    keys = ("observation.state", "observation.environment_state")
    stepped = LeRobotDataset(REPO_ID, root=pusht_dataset, delta_timestamps={k: [-0.1, 0.0] for k in keys})

    def normalized(key, value):
        low, high = (torch.as_tensor(ds.meta.stats[key][k]) for k in ("min", "max"))
        return (value - low) / (high - low) * 2 - 1

    def frame(i):
        item = stepped[int(i)]
        context = torch.cat([normalized(k, item[k]).flatten() for k in keys])
        lag = normalized("action", item["action"]) - normalized(
            "observation.state", item["observation.state"][-1]
        )
        return context, lag, int(item["episode_index"])

    candidates = [frame(j) for j in pool]
    gaps = []
    for context, lag, episode in map(frame, picks):
        others = [(float((context - c).norm()), other_lag) for c, other_lag, e in candidates if e != episode]
        gaps.append(float((min(others, key=lambda d: d[0])[1] - lag).pow(2).sum()))
    assert rows[-1]["step 0"] == pytest.approx(sum(gaps) / len(gaps), rel=1e-4)
    with pytest.raises(SystemExit):
        chunk_errors.main([*argv, "--set", "guidance=2"])  # not an inference field of the policy


@pytest.mark.slow
def test_chunk_errors_score_the_context_read_out_of_a_probed_checkpoint(
    sfm_checkpoint, pusht_dataset, tmp_path
):
    """With context_probe the script adds the read-out's chunk; a zero read-out (zero weights and
    bias) says "no motion" in the relative frame, so its row must equal holding the current state."""
    import torch
    from safetensors.torch import load_file, save_file

    probed = tmp_path / "probed"
    shutil.copytree(sfm_checkpoint, probed)
    config = json.loads((probed / "config.json").read_text())
    config["context_probe"] = 1.0
    (probed / "config.json").write_text(json.dumps(config))
    weights = load_file(probed / "model.safetensors")
    size = config["chunk_size"] * config["output_features"]["action"]["shape"][0]
    for prefix in {k.split("context_encoder.")[0] for k in weights if "context_encoder." in k}:
        weights[f"{prefix}context_readout.weight"] = torch.zeros(size, config["dim"])
        weights[f"{prefix}context_readout.bias"] = torch.zeros(size)
    save_file(weights, probed / "model.safetensors")
    argv = ["--policy-path", str(probed), "--root", str(pusht_dataset), "--repo-id", REPO_ID]
    rows = {
        r["chunk"]: r for r in script("chunk_errors").main([*argv, "--frames", "16", "--neighbours", "0"])
    }
    read = rows["the context read-out's chunk (context_probe; trains the context, never sampled)"]
    held = rows["hold the current state"]
    for column in read:
        if column != "chunk":
            assert read[column] == pytest.approx(held[column], rel=1e-5), column


@pytest.mark.slow
def test_action_gaps_measure_how_hard_the_policy_drives_the_agent(sfm_checkpoint, pusht_dataset):
    """scripts/action_gaps.py: the demonstrations' row by hand, the policy's rows from real rollouts."""
    import math

    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    gaps = script("action_gaps")
    argv = ["--policy-path", str(sfm_checkpoint), "--root", str(pusht_dataset), "--repo-id", REPO_ID]
    rows = gaps.main(
        [
            *argv,
            "--episodes",
            "1",
            "--episode-length",
            "9",
            "--set",
            "chunk_candidates=2,chunk_select=coherent",
        ]
    )
    assert [r["actions"] for r in rows] == [
        "demonstrations",
        "policy (checkpoint's settings)",
        "policy (chunk_candidates=2, chunk_select=coherent)",
    ]
    ds = LeRobotDataset(REPO_ID, root=pusht_dataset)
    frames = ds.hf_dataset.with_format("numpy")
    ahead = np.linalg.norm(np.stack(frames["action"]) - np.stack(frames["observation.state"]), axis=1)
    assert math.isclose(rows[0]["ahead"]["mean"], float(ahead.mean()), rel_tol=1e-6)
    assert rows[0]["new_chunk"] is None
    keypoints = np.stack(frames["observation.environment_state"]).reshape(len(ds), 8, 2)
    same = np.asarray(frames["episode_index"][1:]) == np.asarray(frames["episode_index"][:-1])
    block = np.linalg.norm(keypoints[1:] - keypoints[:-1], axis=-1).mean(-1)[same]
    assert math.isclose(rows[0]["block"]["mean"], float(block.mean()), rel_tol=1e-6)
    assert rows[0]["ahead"]["count"] == len(ds)
    for row in rows[1:]:
        for part in ("ahead", "within", "new_chunk", "block"):
            assert all(np.isfinite(v) and v >= 0 for v in row[part].values()), (row["actions"], part)
        assert row["ahead"]["p90"] >= row["ahead"]["median"]
        # 9 steps of 4-action chunks: 9 actions, 8 moves, of which new chunks' at steps 4 and 8
        counts = [row[part]["count"] for part in ("ahead", "within", "new_chunk", "block")]
        assert counts == [9, 6, 2, 9], (row["actions"], counts)
    with pytest.raises(SystemExit):
        gaps.main([*argv, "--set", "guidance=2"])  # built into the model when loaded: not a --set field


@pytest.mark.slow
def test_action_gaps_name_what_a_dataset_without_keypoints_lacks(pusht_pixels_dataset):
    gaps = script("action_gaps")
    with pytest.raises(SystemExit, match=r"lacks \['observation.environment_state'\].*convert_pusht.py"):
        gaps.demonstration_gaps(REPO_ID, pusht_pixels_dataset)


def test_nearest_demonstration_replays_each_frames_own_chunk_and_plays_lerobot_evals_episodes(
    pusht_dataset, tmp_path
):
    """The bank's lookup of a frame's own observation gives back that frame's demonstrated actions,
    padded with the episode's last action past its end; a short closed-loop run writes its row."""
    import numpy as np

    from lerobot_sfm.data.lerobot_features import load_lerobot_tracks

    nearest = script("nearest_demo_pusht")
    bank = nearest.demonstration_bank(str(pusht_dataset), chunk=16)
    state = load_lerobot_tracks(pusht_dataset, "observation.state").tracks[0].T.numpy()
    keypoints = load_lerobot_tracks(pusht_dataset, "observation.environment_state").tracks[0].T.numpy()
    action = load_lerobot_tracks(pusht_dataset, "action").tracks[0].T.numpy()
    assert len(bank["features"]) == sum(len(t.T) for t in load_lerobot_tracks(pusht_dataset, "action").tracks)
    moving = [t for t in range(1, len(state) - 16) if np.abs(state[t] - state[t - 1]).sum() > 1.0][:5]
    assert moving, "episode 0 moves"
    for t in moving:
        features = nearest.observation_features(state[t - 1], state[t], keypoints[t - 1], keypoints[t])
        np.testing.assert_allclose(
            nearest.nearest_chunk(bank, features, state[t], k=1), action[t : t + 16], atol=1e-4
        )
    last = len(state) - 1
    np.testing.assert_allclose(bank["chunks"][last], np.repeat(action[last:], 16, 0), atol=1e-6)
    # begun at another position, the same chunk moved by the offset; k nearest averaged stay a chunk
    t = moving[0]
    features = nearest.observation_features(state[t - 1], state[t], keypoints[t - 1], keypoints[t])
    shifted = nearest.nearest_chunk(bank, features, state[t] + 10.0, k=1)
    np.testing.assert_allclose(shifted, action[t : t + 16] + 10.0, atol=1e-4)
    assert nearest.nearest_chunk(bank, features, state[t], k=4).shape == (16, 2)

    out = tmp_path / "nearest"
    row = nearest.main(
        ["--root", str(pusht_dataset), "--out", str(out), "--episodes", "2", "--max-steps", "12"]
    )
    saved = json.loads((out / "results.json").read_text())
    assert saved["row"] == row and len(row["max_rewards"]) == 2
    assert all(0.0 <= r <= 1.0 for r in row["max_rewards"]) and row["best_episode"] == max(row["max_rewards"])
    assert saved["protocol"]["seed"] == 1000 and saved["protocol"]["frames"] == len(bank["features"])
    assert_records_its_environment(saved["protocol"])
    with pytest.raises(SystemExit):
        nearest.main(["--root", str(pusht_dataset), "--out", str(out), "--n-action-steps", "17"])
