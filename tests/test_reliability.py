"""Reliability and scale: multi-process training, crash safety, bad inputs, safe loading, fuzzing."""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot_policy_sfm import SFMPolicy  # noqa: E402
from test_policy import (  # noqa: E402
    BIN,
    REPO,
    SMALL,
    SMALL_CLI,
    eval_cmd,
    make_policy,
    observation,
    train_batch,
    train_cmd,
)
from test_pusht_data import REPO_ID, hf_env  # noqa: E402

from lerobot_sfm.library import PrimitiveLibrary, load_library  # noqa: E402

NOISE = ("torchcodec", "ffmpeg", "libav")


def run_ok(cmd: list[str], tmp: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    """Run ``cmd`` in its own process group; past ``timeout`` the group gets SIGTERM, then SIGKILL.
    A launcher's workers (DDP ranks) outlive a SIGKILL of the launcher alone and would keep their
    memory and a core for the rest of the suite (seen once: rank 1 stuck in gloo's teardown after
    "End of training", rank 0 gone); torch's elastic agent starts each rank in a session of its own
    and kills them on SIGTERM, which is why that comes first."""
    proc = subprocess.Popen(
        cmd,
        env=hf_env(tmp),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            stdout, stderr = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            stdout, stderr = proc.communicate()
        pytest.fail(
            f"{' '.join(cmd)}\nstill running after {timeout} s, killed\n{stdout[-2000:]}\n{stderr[-4000:]}"
        )
    except BaseException:  # Ctrl-C: the group, in a session of its own, would not get the SIGINT
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        raise
    out = subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)
    assert out.returncode == 0, f"{' '.join(cmd)}\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    return out


def tiny_train(dataset: Path, out: Path, steps: int, *extra: str, repo_id: str = REPO_ID) -> list[str]:
    cmd = train_cmd(dataset, out, steps, "--policy.type=sfm", *SMALL_CLI, "--batch_size=4", *extra)
    return [c if not c.startswith("--dataset.repo_id=") else f"--dataset.repo_id={repo_id}" for c in cmd]


def trained_policy(tmp_path: Path) -> SFMPolicy:
    policy = make_policy()
    policy.train()
    policy.forward(train_batch())
    policy.eval()
    return policy


# ------------------------------------------------------------------------- 1. multi-process training


@pytest.mark.slow
def test_two_process_training_writes_a_checkpoint_that_loads_and_evaluates(pusht_dataset, tmp_path):  # noqa: F811
    """Two CPU processes (DDP over gloo). ``accelerate launch --cpu`` runs ONE process on accelerate
    1.16 (its ``--cpu`` branch is the simple launcher); ``--multi_gpu`` on a machine without GPUs
    starts torch.distributed.run, and lerobot's ``Accelerator(cpu=True)`` then trains MULTI_CPU."""
    out = tmp_path / "ddp"
    launch = [str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1"]
    launch += ["--mixed_precision", "no", "--dynamo_backend", "no", str(BIN / "lerobot-train")]
    cmd = launch + tiny_train(pusht_dataset, out, 4, "--save_freq=4")[1:]
    log = run_ok(cmd, tmp_path, timeout=240)
    assert "Effective batch size: 4 x 2 = 8" in log.stdout + log.stderr, "two processes took part"
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    policy = SFMPolicy.from_pretrained(ckpt)
    assert bool(policy.atoms_initialized) and torch.isfinite(policy.model.dictionary.atoms).all()
    assert (ckpt / "primitive_library" / "library.safetensors").is_file()
    cmd = eval_cmd(ckpt, "environment_state_agent_pos", tmp_path / "eval")
    cmd[cmd.index("--env.episode_length=20")] = "--env.episode_length=10"
    run_ok(cmd, tmp_path)
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


DDP_SCRIPT = """
import sys, torch, torch.distributed as dist
sys.path.insert(0, {tests!r})
from test_policy import make_policy, train_batch
dist.init_process_group("gloo")
rank = dist.get_rank()
policy = make_policy()
policy.train()
ddp = torch.nn.parallel.DistributedDataParallel(policy)
loss, _ = ddp(train_batch(seed=10 + rank))  # each rank sees a different first batch
loss.backward()
atoms = policy.model.dictionary.atoms.detach().clone()
gathered = [torch.zeros_like(atoms) for _ in range(2)]
dist.all_gather(gathered, atoms)
if rank == 0:
    print("SAME" if torch.equal(gathered[0], gathered[1]) else "DIFFERENT", flush=True)
# DDP's reducer goes before the process group, and both ranks leave together: destroying the group
# under a live reducer, or while the other rank is still in a collective, can abort in gloo's teardown
del ddp
dist.barrier()
dist.destroy_process_group()
"""


def test_atoms_seeded_under_ddp_are_identical_on_every_rank(tmp_path):
    """Data seeding runs in the first forward, after DDP has broadcast the parameters: without a
    broadcast each rank would keep atoms from its own batch and the replicas would drift apart."""
    script = tmp_path / "ddp_seed.py"
    script.write_text(DDP_SCRIPT.format(tests=str(REPO / "tests")))
    cmd = [str(BIN / "torchrun"), "--nproc_per_node", "2", "--master_port", "29517", str(script)]
    out = run_ok(cmd, tmp_path, timeout=120)
    assert "SAME" in out.stdout, out.stdout[-2000:] + out.stderr[-2000:]


# ------------------------------------------------------------------------- 2. crash safety


def _last_step(out: Path) -> int:
    """The step of ``checkpoints/last``: LeRobot points it at a checkpoint only once all of it (weights,
    then the training state, whose step file comes first) is written, so it is the one to resume from."""
    last = out / "checkpoints" / "last"
    return int(last.resolve().name) if last.exists() else 0


@pytest.mark.slow
def test_kill_9_then_resume_from_last_checkpoint(pusht_dataset, tmp_path):  # noqa: F811
    out = tmp_path / "crash"
    cmd = tiny_train(pusht_dataset, out, 200, "--save_freq=5", "--log_freq=50")
    proc = subprocess.Popen(
        cmd, env=hf_env(tmp_path), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + 180
        while _last_step(out) < 5 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert proc.poll() is None, "training ended before it could be killed"
        last = _last_step(out)  # complete; 'last' may move on (or briefly vanish) while we kill
        assert last >= 5, "no checkpoint within 180 s"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    # every checkpoint folder on disk is complete: nothing half-written, no staging leftovers
    for ckpt in (out / "checkpoints").glob("[0-9]*"):
        model = ckpt / "pretrained_model"
        if not (model / "model.safetensors").is_file():
            continue  # killed before this step's folder got its weights (LeRobot writes in place)
        if int(ckpt.name) <= last:
            SFMPolicy.from_pretrained(model)  # loads: weights complete, config valid
            load_library(model / "primitive_library")
        assert not list(model.glob(".*")), f"temporary files left in {model}: {list(model.glob('.*'))}"
    resume_from = out / "checkpoints" / f"{last:06d}" / "pretrained_model" / "train_config.json"
    log = run_ok(
        [
            str(BIN / "lerobot-train"),
            "--resume=true",
            f"--config_path={resume_from}",
            f"--steps={last + 4}",
            "--log_freq=1",
        ],
        tmp_path,
    )
    assert f"step:{last + 1} " in log.stdout + log.stderr, "training went on at the step after the checkpoint"
    state = out / "checkpoints" / f"{last + 4:06d}" / "training_state" / "training_step.json"
    assert json.loads(state.read_text())["step"] == last + 4


def test_interrupted_save_keeps_the_previous_files(tmp_path, monkeypatch):
    """A save that dies half-way (weights half-written, then the process is interrupted) leaves the
    previous config, weights, library and picture in place, and no temporary files."""
    import lerobot.policies.pretrained as pretrained

    import lerobot_sfm.viz as viz

    policy = trained_policy(tmp_path)
    ckpt = tmp_path / "ckpt"
    policy.save_pretrained(ckpt)
    before = {p.relative_to(ckpt): p.read_bytes() for p in ckpt.rglob("*") if p.is_file()}

    def dies_half_way(model, filename, *a, **k):
        Path(filename).write_bytes(b"half")
        raise KeyboardInterrupt

    with torch.no_grad():
        policy.model.dictionary.atoms.add_(1.0)
    monkeypatch.setattr(pretrained, "save_model_as_safetensor", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        policy.save_pretrained(ckpt)
    monkeypatch.undo()

    def plot_dies(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(viz, "plot_library", plot_dies)
    with pytest.raises(KeyboardInterrupt):
        policy.save_pretrained(ckpt)  # weights and library are new now, the picture fails
    monkeypatch.undo()
    after = {p.relative_to(ckpt): p for p in ckpt.rglob("*") if p.is_file()}
    assert set(after) == set(before), "no temporary or partial files left behind"
    assert after[Path("primitive_library.png")].read_bytes() == before[Path("primitive_library.png")]
    loaded = SFMPolicy.from_pretrained(ckpt)
    torch.testing.assert_close(loaded.model.dictionary.atoms, policy.model.dictionary.atoms)
    load_library(ckpt / "primitive_library")


# ------------------------------------------------------------------------- 3. bad input


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_observations_and_actions_are_named(bad):
    policy = make_policy()
    policy.eval()
    obs = observation(train_batch())
    obs["observation.state"][2, 1] = bad
    with pytest.raises(ValueError, match="observation.state.*NaN or inf"):
        policy.select_action(obs)
    assert not policy._queues["action"], "no action queued from a bad observation"
    policy.train()
    batch = train_batch()
    batch["action"][1, 3, 0] = bad
    with pytest.raises(ValueError, match="action holds NaN or inf"):
        policy.forward(batch)
    assert not bool(policy.atoms_initialized), "a rejected batch does not seed the atoms"


@pytest.mark.parametrize(
    "key, shape, match",
    [
        ("observation.state", (4, 2, 3), r"'observation.state' has per-step shape \(3,\).*built with \(2,\)"),
        ("observation.environment_state", (4, 2, 10), r"observation.environment_state' has per-step shape"),
        ("action", (4, 8, 3), r"'action' must be \(B, chunk_size, 2\)"),
        ("observation.state", (4, 5, 2), "holds 5 observation steps, the policy uses 2"),
    ],
)
def test_wrong_feature_shapes_are_named(key, shape, match):
    policy = make_policy()
    policy.train()
    batch = train_batch()
    batch[key] = torch.zeros(shape)
    with pytest.raises(ValueError, match=match):
        policy.forward(batch)
    if key.startswith("observation."):
        policy.eval()
        obs = observation(train_batch())
        obs[key] = torch.zeros(shape[0], shape[-1])
        if shape[1] != 5:
            with pytest.raises(ValueError, match="per-step shape"):
                policy.select_action(obs)


@pytest.mark.parametrize("missing", ["observation.state", "observation.environment_state", "action"])
def test_missing_features_are_named(missing):
    policy = make_policy()
    policy.train()
    batch = train_batch()
    del batch[missing]
    with pytest.raises(ValueError, match=f"'{missing}'"):
        policy.forward(batch)
    if missing != "action":
        policy.eval()
        obs = observation(train_batch())
        del obs[missing]
        with pytest.raises(ValueError, match=f"lacks '{missing}'"):
            policy.select_action(obs)


def _empty_dataset(root: Path) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    spec = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create("local/empty", fps=10, features=spec, root=root, use_videos=False)
    ds.finalize()
    return root


def test_empty_dataset_fails_before_anything_is_written(tmp_path):
    """0 episodes / 0 frames. LeRobot 0.6.1 raises first: it finds no data files under the root,
    takes the local copy for an incomplete cache and tries to download; offline that is
    ``OfflineModeIsEnabled`` naming the repo (online: a Hub 404). The policy never sees a batch."""
    root = _empty_dataset(tmp_path / "empty")
    out = tmp_path / "out"
    cmd = tiny_train(root, out, 2, repo_id="local/empty")
    res = subprocess.run(cmd, env=hf_env(tmp_path), capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode != 0
    assert "Creating dataset" in res.stdout + res.stderr
    assert "local/empty" in res.stderr and "offline mode is enabled" in res.stderr
    assert not (out / "checkpoints").exists(), "nothing written"
    # the policy's own path: an empty batch is refused with a clear error, not a torch traceback
    policy = make_policy()
    policy.train()
    batch = {k: v[:0] for k, v in train_batch().items()}
    with pytest.raises(ValueError, match="no fully valid segment"):
        policy.forward(batch)


def _so101_state_only(shared_data: Path, dst: Path) -> Path:
    """A copy of the SO-101 dataset with its (absent) video features dropped from meta/info.json."""
    shutil.copytree(shared_data / "lerobot_v3_so101", dst)
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    info_path = dst / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"] = {k: v for k, v in info["features"].items() if v["dtype"] != "video"}
    info_path.write_text(json.dumps(info, indent=2))
    return dst


@pytest.mark.slow
def test_dataset_without_its_videos(shared_data, tmp_path):
    """LeRobot 0.6.1 refuses to open a dataset whose info.json lists videos that are not on disk, even
    when the policy reads no image: it takes the folder for an incomplete cache and tries the Hub
    (offline: ``OfflineModeIsEnabled``). Dropping the video features from a copy's info.json trains
    on the state; a policy that asks for the camera then fails naming the missing feature."""
    src = shared_data / "lerobot_v3_so101"
    if not src.is_dir():
        pytest.skip("lerobot_v3_so101 not in the shared data")
    assert not (src / "videos").exists(), "the shared copy is expected to lack its videos"
    res = subprocess.run(
        tiny_train(src, tmp_path / "as_is", 2, repo_id="local/so101"),
        env=hf_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert res.returncode != 0 and "offline mode is enabled" in res.stderr
    assert not (tmp_path / "as_is" / "checkpoints").exists()

    root = _so101_state_only(shared_data, tmp_path / "so101")
    run_ok(tiny_train(root, tmp_path / "state", 2, "--save_freq=2", repo_id="local/so101"), tmp_path)
    config = json.loads(
        (tmp_path / "state" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text()
    )
    assert set(config["input_features"]) == {"observation.state"}
    assert config["output_features"]["action"]["shape"] == [6]

    # asking for the front camera: the batch has no such key, the policy says which
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot_policy_sfm import SFMConfig

    ds = LeRobotDataset("local/so101", root=root, delta_timestamps={"action": [i / 30 for i in range(8)]})
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    cfg = SFMConfig(
        device="cpu",
        **SMALL,
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (6,)),
            "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 480, 640)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))},
    )
    policy = SFMPolicy(cfg)
    policy.train()
    with pytest.raises(ValueError, match="lacks 'observation.images.front'"):
        policy.forward(batch)


def test_config_of_another_policy_type_is_refused(tmp_path):
    policy = trained_policy(tmp_path)
    policy.save_pretrained(tmp_path / "ckpt")
    path = tmp_path / "ckpt" / "config.json"
    config = json.loads(path.read_text())
    path.write_text(json.dumps({**config, "type": "act"}))
    with pytest.raises(ValueError, match="type 'act', not 'sfm'"):
        SFMPolicy.from_pretrained(tmp_path / "ckpt")
    path.write_text(json.dumps({**config, "bogus_knob": 3}))
    with pytest.raises(ValueError, match=r"does not know: \['bogus_knob'\]"):
        SFMPolicy.from_pretrained(tmp_path / "ckpt")
    path.write_text(json.dumps({**config, "num_atoms": "many"}))
    with pytest.raises(ValueError, match="not a valid SFM config"):
        SFMPolicy.from_pretrained(tmp_path / "ckpt")
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        SFMPolicy.from_pretrained(tmp_path / "ckpt")
    path.unlink()
    with pytest.raises(FileNotFoundError, match="config.json not found"):
        SFMPolicy.from_pretrained(tmp_path / "ckpt")
    from lerobot.policies.act.configuration_act import ACTConfig

    with pytest.raises(ValueError, match="needs an SFMConfig"):
        SFMPolicy(ACTConfig(device="cpu"))


# ------------------------------------------------------------------------- 4. loading never unpickles


def test_loading_policy_and_library_never_unpickles(tmp_path, monkeypatch):
    import pickle

    policy = trained_policy(tmp_path)
    policy.save_pretrained(tmp_path / "ckpt")

    def refuse(*a, **k):
        raise AssertionError("unpickling during load")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    loaded = SFMPolicy.from_pretrained(tmp_path / "ckpt")
    library = load_library(tmp_path / "ckpt" / "primitive_library")
    torch.testing.assert_close(library.atoms, policy.model.dictionary.atoms.detach())
    torch.testing.assert_close(loaded.model.dictionary.atoms, policy.model.dictionary.atoms)


# ------------------------------------------------------------------------- 5. fuzzing

FUZZ = settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def library_files(tmp_path_factory) -> dict[str, bytes]:
    lib = PrimitiveLibrary(atoms=torch.randn(3, 2, 4), width_logits=torch.zeros(3), usage=torch.ones(3))
    d = lib.save(tmp_path_factory.mktemp("lib") / "lib")
    return {name: (d / name).read_bytes() for name in ("library.safetensors", "library.json")}


def _load(tmp_path: Path, files: dict[str, bytes]) -> None:
    d = tmp_path / "fuzzlib"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    for name, data in files.items():
        (d / name).write_bytes(data)
    try:
        load_library(d)
    except (ValueError, FileNotFoundError):
        pass


def _mutate(data: bytes, edits: list[tuple[int, int]], cut: int | None) -> bytes:
    buf = bytearray(data)
    for pos, byte in edits:
        buf[pos % len(buf)] = byte
    return bytes(buf[:cut] if cut is not None else buf)


@FUZZ
@given(
    which=st.sampled_from(["library.safetensors", "library.json"]),
    edits=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=6),
    cut=st.none() | st.integers(0, 2000),
)
def test_fuzz_mutated_library_files(library_files, tmp_path, which, edits, cut):
    _load(tmp_path, {**library_files, which: _mutate(library_files[which], edits, cut)})


@FUZZ
@given(
    tensors=st.binary(max_size=300),
    meta=st.one_of(
        st.binary(max_size=200),
        st.recursive(
            st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
            lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=8), c, max_size=4),
            max_leaves=8,
        ).map(lambda v: json.dumps(v).encode()),
    ),
    drop=st.sampled_from([None, "library.safetensors", "library.json"]),
)
def test_fuzz_random_library_files(library_files, tmp_path, tensors, meta, drop):
    files = {"library.safetensors": tensors, "library.json": meta}
    if drop:
        files.pop(drop)
    _load(tmp_path, files)


@FUZZ
@given(
    meta=st.fixed_dictionaries(
        {},
        optional={
            "format": st.sampled_from(["lerobot_sfm.primitive_library", "x"]),
            "format_version": st.integers(-2, 3) | st.text(max_size=3) | st.none(),
            "num_atoms": st.integers(-1, 5) | st.text(max_size=3),
            "channels": st.integers(-1, 3) | st.none(),
            "max_len": st.integers(-1, 5) | st.floats(),
            "alpha": st.floats() | st.text(max_size=3) | st.none(),
            "frame": st.text(max_size=10) | st.integers(),
            "scale": st.floats() | st.none() | st.lists(st.integers(), max_size=2),
            "info": st.none()
            | st.integers()
            | st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
        },
    )
)
def test_fuzz_library_json_fields(library_files, tmp_path, meta):
    """Structurally valid JSON with wrong, missing or mistyped fields over valid tensors."""
    _load(
        tmp_path,
        {
            "library.safetensors": library_files["library.safetensors"],
            "library.json": json.dumps(meta).encode(),
        },
    )


@FUZZ
@given(
    text=st.text(alphabet=st.sampled_from(list("0123456789 .-+e\t\nnaif#,")), max_size=300),
    num_coords=st.integers(1, 3),
)
def test_fuzz_eth_ucy_track_text(tmp_path, text, num_coords):
    from lerobot_sfm.data.eth_ucy import read_track_file

    path = tmp_path / "tracks.txt"
    path.write_text(text)
    try:
        tracks = read_track_file(path, num_coords)
    except ValueError:
        return
    assert all(t.shape[0] == num_coords for t in tracks.tracks)


@FUZZ
@given(data=st.binary(max_size=400), valid_prefix=st.booleans())
@example(data=b"\x08\x00", valid_prefix=False)  # Example.features as a varint: once a TypeError
def test_fuzz_tfrecord_and_example_parsing(tmp_path, data, valid_prefix):
    from lerobot_sfm.data import rlds

    path = tmp_path / "shard.tfrecord"
    path.write_bytes(data)
    try:
        for record in rlds.iter_tfrecord(path, check_crc=valid_prefix):
            rlds.parse_example(record)
    except ValueError:
        pass
    try:
        rlds.parse_example(data)
    except ValueError:
        pass


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
