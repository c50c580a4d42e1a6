"""Hub artifacts of the SFM policy: card, picture and primitive library next to the weights; loading by
repo id through a hand-laid Hub cache offline; init from a library; pushes that fail clearly offline."""

import hashlib
import importlib
import json
import shutil
from pathlib import Path

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot_policy_sfm import SFMConfig, SFMPolicy, make_sfm_pre_post_processors

from lerobot_sfm.library import PrimitiveLibrary, load_library

SMALL = dict(
    num_atoms=8, max_atom_len=4, dim=32, depth=1, heads=2, context_hidden=32, chunk_size=8, n_action_steps=4
)
REVISION = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture
def offline_hub(tmp_path, monkeypatch):
    """HF_HUB_OFFLINE=1 with an empty Hub cache under tmp_path; returns $HF_HOME/hub."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf_lerobot"))
    import huggingface_hub.constants

    importlib.reload(huggingface_hub.constants)
    yield tmp_path / "hf" / "hub"
    monkeypatch.undo()
    importlib.reload(huggingface_hub.constants)


def features():
    return dict(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
            "observation.environment_state": PolicyFeature(FeatureType.ENV, (16,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
    )


def make_policy(seed=0, **kw) -> SFMPolicy:
    torch.manual_seed(seed)
    return SFMPolicy(SFMConfig(device="cpu", **SMALL, **features(), **kw))


def stats():
    def mm(n, lo, hi):
        return {"min": torch.full((n,), lo), "max": torch.full((n,), hi)}

    return {
        "observation.state": mm(2, 0.0, 512.0),
        "observation.environment_state": mm(16, 0.0, 512.0),
        "action": mm(2, 0.0, 512.0),
    }


def observation(seed=1):
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.rand(3, 2, generator=g) * 512,
        "observation.environment_state": torch.rand(3, 16, generator=g) * 512,
    }


def act(policy, pre, post, obs):
    policy.reset()
    batch = pre(dict(obs))
    noise = torch.randn(
        3, policy.config.num_atoms, policy.config.chunk_size, generator=torch.Generator().manual_seed(5)
    )
    return post(policy.predict_action_chunk(batch, noise=noise))


def save_all(policy, directory: Path) -> Path:
    pre, post = make_sfm_pre_post_processors(policy.config, stats())
    policy.save_pretrained(directory)
    pre.save_pretrained(directory)
    post.save_pretrained(directory)
    return directory


def lay_out_cache(hub_dir: Path, repo_id: str, files: Path) -> Path:
    """Exactly huggingface_hub's layout: models--<org>--<name>/refs/main -> snapshots/<revision>/<files>."""
    repo = hub_dir / f"models--{repo_id.replace('/', '--')}"
    shutil.copytree(files, repo / "snapshots" / REVISION)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(REVISION)
    return repo


def digest(directory: Path) -> dict[str, str]:
    return {
        str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


def test_save_pretrained_writes_card_picture_and_library(tmp_path):
    policy = make_policy(dataset_repo_id="local/pusht_sfm")
    policy.set_eval_info({"overall": {"avg_max_reward": 0.25, "pc_success": 4.0, "n_episodes": 50}})
    out = save_all(policy, tmp_path / "pretrained")
    names = {p.name for p in out.iterdir()}
    assert {"config.json", "model.safetensors", "README.md", "primitive_library.png"} <= names
    assert {"policy_preprocessor.json", "policy_postprocessor.json"} <= names
    assert (out / "primitive_library.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    card = (out / "README.md").read_text()
    assert "![primitive library](primitive_library.png)" in card
    assert "| avg_max_reward | 0.25 |" in card and "| pc_success | 4 |" in card
    assert "local/pusht_sfm" in card and "`observation.environment_state`" in card

    lib = load_library(out / "primitive_library")
    assert lib.frame == "position" and lib.scale == 1.0
    assert lib.info["dataset_repo_id"] == "local/pusht_sfm" and lib.info["action_frame"] == "relative"
    assert lib.info["features"]["output"]["action"] == {"type": "ACTION", "shape": [2]}
    torch.testing.assert_close(lib.atoms, policy.model.dictionary.atoms.detach())


def test_card_reads_eval_info_json_next_to_the_weights(tmp_path):
    out = tmp_path / "pretrained"
    out.mkdir()
    (out / "eval_info.json").write_text(json.dumps({"overall": {"avg_max_reward": 0.125, "pc_success": 0.0}}))
    make_policy().save_pretrained(out)
    assert "| avg_max_reward | 0.125 |" in (out / "README.md").read_text()
    make_policy().save_pretrained(tmp_path / "b")
    assert "No evaluation numbers" in (tmp_path / "b" / "README.md").read_text()


def test_dataset_repo_id_is_recorded_from_make_policy_metadata():
    class Meta:
        repo_id = "someone/data"

    policy = SFMPolicy(SFMConfig(device="cpu", **SMALL, **features()), dataset_meta=Meta())
    assert policy.config.dataset_repo_id == "someone/data"
    assert policy.primitive_library().info["dataset_repo_id"] == "someone/data"


def test_from_pretrained_by_repo_id_through_the_offline_cache(tmp_path, offline_hub):
    policy = make_policy()
    local = save_all(policy, tmp_path / "pretrained")
    with pytest.raises((OSError, ValueError)):  # nothing cached yet, no network
        SFMPolicy.from_pretrained("someone/sfm-tiny")
    lay_out_cache(offline_hub, "someone/sfm-tiny", local)

    loaded = SFMPolicy.from_pretrained("someone/sfm-tiny")
    pre = PolicyProcessorPipeline.from_pretrained(
        "someone/sfm-tiny", config_filename="policy_preprocessor.json"
    )
    post = PolicyProcessorPipeline.from_pretrained(
        "someone/sfm-tiny",
        config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    ref_pre, ref_post = make_sfm_pre_post_processors(policy.config, stats())
    policy.eval()
    expected = act(policy, ref_pre, ref_post, observation())
    got = act(loaded, pre, post, observation())
    assert expected.shape == (3, 8, 2) and expected.abs().max() > 1.5, "unnormalized to the stats' range"
    torch.testing.assert_close(got, expected)
    # the library alone, from a directory and from the policy repo's subfolder in the cache
    lib = load_library(
        offline_hub / "models--someone--sfm-tiny" / "snapshots" / REVISION / "primitive_library"
    )
    torch.testing.assert_close(lib.atoms, policy.model.dictionary.atoms.detach())


def test_library_as_its_own_repo_initialises_a_new_policy(tmp_path, offline_hub):
    source = make_policy(seed=0)
    with torch.no_grad():
        source.model.dictionary.atoms.normal_()
        source.frame_scale.fill_(0.37)  # as if measured on its training data
    lay_out_cache(offline_hub, "someone/sfm-library", source.primitive_library().save(tmp_path / "lib"))
    fresh = make_policy(seed=1, init_library="someone/sfm-library")
    torch.testing.assert_close(fresh.model.dictionary.atoms, source.model.dictionary.atoms)
    assert bool(fresh.atoms_initialized), "no data seeding over the library's atoms"
    assert float(fresh.frame_scale) == pytest.approx(0.37), "the atoms keep their units"
    fresh.train()
    before = fresh.model.dictionary.atoms.detach().clone()
    batch = {
        "observation.state": torch.rand(4, 2, 2),
        "observation.environment_state": torch.rand(4, 2, 16),
        "action": torch.rand(4, 8, 2),
    }
    fresh.forward(batch)
    torch.testing.assert_close(fresh.model.dictionary.atoms.detach(), before)
    # from a directory too; and a saved policy reloads without the library source
    from_dir = make_policy(seed=2, init_library=str(tmp_path / "lib"))
    torch.testing.assert_close(from_dir.model.dictionary.atoms, source.model.dictionary.atoms)
    from_dir.save_pretrained(tmp_path / "pol")
    shutil.rmtree(tmp_path / "lib")
    reloaded = SFMPolicy.from_pretrained(tmp_path / "pol")
    torch.testing.assert_close(reloaded.model.dictionary.atoms, source.model.dictionary.atoms)


def test_init_library_mismatch_or_wrong_frame_is_a_clear_error(tmp_path):
    make_policy().primitive_library().save(tmp_path / "lib")
    with pytest.raises(ValueError, match=r"init_library=.*num_atoms, channels and max_atom_len"):
        SFMPolicy(
            SFMConfig(
                device="cpu", **{**SMALL, "num_atoms": 6}, **features(), init_library=str(tmp_path / "lib")
            )
        )
    lib = PrimitiveLibrary.load(tmp_path / "lib")
    lib.frame = "displacement"
    lib.save(tmp_path / "disp")
    with pytest.raises(ValueError, match="'displacement' frame"):
        make_policy(init_library=str(tmp_path / "disp"))
    with pytest.raises(ValueError, match="neither a directory nor a Hub repo id"):
        make_policy(init_library=str(tmp_path / "missing"))


def test_push_without_network_says_so_and_keeps_local_files(tmp_path, offline_hub):
    policy = make_policy()
    local = save_all(policy, tmp_path / "pretrained")
    before = digest(local)
    pre, post = make_sfm_pre_post_processors(policy.config, stats())
    with pytest.raises(ConnectionError, match=r"'someone/x'.*HF_HUB_OFFLINE.*local file is kept"):
        policy.push_to_hub("someone/x", preprocessor=pre, postprocessor=post, eval_info={"pc_success": 1.0})
    with pytest.raises(ConnectionError, match="someone/x"):
        policy.push_to_hub("someone/x")
    with pytest.raises(ConnectionError, match="could not push the primitive library to 'someone/lib'"):
        policy.push_library_to_hub("someone/lib")

    class Cfg:  # what lerobot-train passes to push_model_to_hub
        def save_pretrained(self, directory):
            Path(directory, "train_config.json").write_text("{}")

    policy.config.repo_id = "someone/trained"
    with pytest.raises(ConnectionError, match="'someone/trained'.*kept"):
        policy.push_model_to_hub(Cfg())
    assert digest(local) == before
