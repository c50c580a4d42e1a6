"""The primitive library artifact: round trip, atomic writes, clear errors, initialising a model."""

import json

import pytest
import torch

from lerobot_sfm.library import PrimitiveLibrary, load_library
from lerobot_sfm.model import SFMModel, SFMModelConfig
from lerobot_sfm.primitives import PrimitiveDictionary


def library() -> PrimitiveLibrary:
    d = PrimitiveDictionary(5, 2, 6)
    with torch.no_grad():
        d.atoms.normal_()
        d.width_logits.normal_()
    return PrimitiveLibrary.from_dictionary(
        d, frame="displacement", scale=2.5, usage=torch.arange(5.0), info={"data": "test"}
    )


def test_round_trip_and_model_initialisation(tmp_path):
    lib = library()
    lib.save(tmp_path / "lib")
    assert sorted(p.name for p in (tmp_path / "lib").iterdir()) == [
        "README.md",
        "library.json",
        "library.safetensors",
    ]
    back = load_library(tmp_path / "lib")
    assert torch.equal(back.atoms, lib.atoms) and torch.equal(back.width_logits, lib.width_logits)
    assert back.frame == "displacement" and back.scale == 2.5 and torch.equal(back.usage, lib.usage)
    model = SFMModel(SFMModelConfig(channels=2, length=12, num_atoms=5, max_atom_len=6))
    back.load_into(model.dictionary)
    assert torch.equal(model.dictionary.effective_atoms().detach(), lib.effective_atoms)


def test_shape_mismatch_names_the_fields(tmp_path):
    model = SFMModel(SFMModelConfig(channels=2, length=12, num_atoms=4, max_atom_len=6))
    with pytest.raises(ValueError, match="num_atoms, channels and max_atom_len"):
        library().load_into(model.dictionary)


def test_truncated_or_missing_files_give_clear_errors(tmp_path):
    path = library().save(tmp_path / "lib")
    weights = path / "library.safetensors"
    weights.write_bytes(weights.read_bytes()[:50])
    with pytest.raises(ValueError, match="missing, truncated or corrupt"):
        load_library(path)
    (path / "library.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_library(path)
    (path / "library.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="not a lerobot_sfm primitive library"):
        load_library(path)


def test_a_failed_save_keeps_the_previous_library(tmp_path, monkeypatch):
    path = library().save(tmp_path / "lib")
    before = (path / "library.safetensors").read_bytes()
    import lerobot_sfm.library as lib_mod

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(lib_mod, "save_file", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        library().save(path)
    assert (path / "library.safetensors").read_bytes() == before
    assert not list(path.glob(".*.tmp"))  # no half-written temporary left behind


def test_hub_ids_resolve_offline_through_the_cache_or_fail_clearly(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    import importlib

    import huggingface_hub.constants

    importlib.reload(huggingface_hub.constants)
    with pytest.raises(ValueError, match="HF_HUB_OFFLINE is set and the repo is not in the local Hub cache"):
        load_library("someone/no-such-library")
    # Lay out the cache exactly as huggingface_hub does: refs/main -> snapshots/<revision>/files.
    revision = "0123456789abcdef0123456789abcdef01234567"
    repo = tmp_path / "hf" / "hub" / "models--someone--lib"
    library().save(repo / "snapshots" / revision)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(revision)
    assert load_library("someone/lib").frame == "displacement"


def test_push_without_network_says_so_and_keeps_local_files(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import importlib

    import huggingface_hub.constants

    importlib.reload(huggingface_hub.constants)
    lib = library()
    path = lib.save(tmp_path / "lib")
    with pytest.raises(ConnectionError, match="could not push the primitive library"):
        lib.push_to_hub("someone/lib")
    assert (path / "library.safetensors").exists()


def test_saved_files_are_readable_by_others_as_plain_files_are(tmp_path):
    import os
    import stat

    out = PrimitiveLibrary(atoms=torch.randn(3, 2, 4), width_logits=torch.zeros(3)).save(tmp_path / "lib")
    umask = os.umask(0)
    os.umask(umask)
    for f in out.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask, f"{f.name} kept mkstemp's private mode"
