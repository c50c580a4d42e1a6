"""The primitive library as a stand-alone artifact: ``library.safetensors`` + ``library.json`` (+ card).

It holds the learned atoms and lengths and the frame they compose in, so a library fitted on one
dataset can be inspected, published on the Hub, and used to initialise a new model. Loading reads
safetensors and JSON only (never pickle), and every write goes to a temporary file first and is
renamed into place, so an interrupted save never leaves a half-written library.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from .primitives import PrimitiveDictionary

TENSORS = "library.safetensors"
META = "library.json"
CARD = "README.md"
FORMAT_VERSION = 1


@dataclass
class PrimitiveLibrary:
    """Atoms ``(M, C, K)``, width logits ``(M,)`` and what is needed to read them.

    Attributes:
        atoms: raw atoms ``d_j``.
        width_logits: ``phi_j``.
        alpha: length-mask steepness.
        frame: the coordinate frame the atoms compose in (``position`` or ``displacement``).
        scale: physical units per model unit.
        usage: optional ``(M,)`` steps owned by each atom over the training data.
        info: free-form provenance (dataset, steps, metrics).
    """

    atoms: Tensor
    width_logits: Tensor
    alpha: float = 4.0
    frame: str = "position"
    scale: float = 1.0
    usage: Tensor | None = None
    info: dict = field(default_factory=dict)

    @classmethod
    def from_dictionary(cls, dictionary: PrimitiveDictionary, **kwargs) -> PrimitiveLibrary:
        return cls(
            atoms=dictionary.atoms.detach().cpu().clone(),
            width_logits=dictionary.width_logits.detach().cpu().clone(),
            alpha=dictionary.alpha,
            **kwargs,
        )

    def to_dictionary(self) -> PrimitiveDictionary:
        m, c, k = self.atoms.shape
        d = PrimitiveDictionary(m, c, k, alpha=self.alpha)
        self.load_into(d)
        return d

    @torch.no_grad()
    def load_into(self, dictionary: PrimitiveDictionary) -> None:
        """Copy these atoms into an existing dictionary of the same shape (to initialise a model)."""
        if tuple(dictionary.atoms.shape) != tuple(self.atoms.shape):
            raise ValueError(
                f"the library's atoms are (M, C, K) = {tuple(self.atoms.shape)} but the model's dictionary is "
                f"{tuple(dictionary.atoms.shape)}: set num_atoms, channels and max_atom_len to match"
            )
        dictionary.atoms.copy_(self.atoms)
        dictionary.width_logits.copy_(self.width_logits)
        dictionary.alpha = self.alpha

    @property
    def integer_widths(self) -> Tensor:
        return self.to_dictionary().integer_widths().detach().long()

    @property
    def effective_atoms(self) -> Tensor:
        return self.to_dictionary().effective_atoms().detach()

    def metadata(self) -> dict:
        m, c, k = self.atoms.shape
        return {
            "format": "lerobot_sfm.primitive_library",
            "format_version": FORMAT_VERSION,
            "num_atoms": m,
            "channels": c,
            "max_len": k,
            "alpha": self.alpha,
            "frame": self.frame,
            "scale": self.scale,
            "widths": self.integer_widths.tolist(),
            "info": self.info,
        }

    def save(self, directory: str | Path, card: str | None = None) -> Path:
        """Write the library into ``directory`` atomically; returns the directory."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {
            "atoms": self.atoms.contiguous(),
            "width_logits": self.width_logits.contiguous(),
            "effective_atoms": self.effective_atoms.contiguous(),
        }
        if self.usage is not None:
            tensors["usage"] = self.usage.detach().cpu().float().contiguous()
        atomic_write(directory / TENSORS, lambda p: save_file(tensors, str(p), metadata={"format": "pt"}))
        text = json.dumps(self.metadata(), indent=2)
        atomic_write(directory / META, lambda p: Path(p).write_text(text))
        atomic_write(directory / CARD, lambda p: Path(p).write_text(card or self.card()))
        return directory

    def card(self) -> str:
        meta = self.metadata()
        return (
            "---\nlibrary_name: lerobot_sfm\ntags: [lerobot_sfm, motion-primitives, robotics]\n---\n"
            f"# Primitive library\n\n{meta['num_atoms']} atoms of {meta['channels']} coordinates and at most "
            f"{meta['max_len']} steps, composing in the `{self.frame}` frame (scale {self.scale:.4g}).\n\n"
            "Load it with `lerobot_sfm.library.load_library(<repo id or directory>)`.\n\n"
            f"```json\n{json.dumps(self.info, indent=2)}\n```\n"
        )

    @classmethod
    def load(cls, source: str | Path) -> PrimitiveLibrary:
        """Load from a directory, or from a Hub repo id (resolved through the local Hub cache offline)."""
        directory = resolve(source, (TENSORS, META))
        try:
            meta = json.loads((directory / META).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(
                f"{directory / META} is missing or not valid JSON ({err}); re-save the library"
            ) from err
        if not isinstance(meta, dict):
            raise ValueError(f"{directory / META} must hold a JSON object, got {type(meta).__name__}")
        if meta.get("format") != "lerobot_sfm.primitive_library":
            raise ValueError(
                f"{directory / META} is not a lerobot_sfm primitive library (format={meta.get('format')!r})"
            )
        try:
            version = int(meta.get("format_version", 0))
            shape = (int(meta["num_atoms"]), int(meta["channels"]), int(meta["max_len"]))
            alpha, scale, frame = float(meta["alpha"]), float(meta["scale"]), meta["frame"]
            info = meta.get("info") or {}
            if not isinstance(frame, str) or not isinstance(info, dict):
                raise TypeError("'frame' must be a string and 'info' an object")
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise ValueError(
                f"{directory / META} lacks or mistypes a field ({type(err).__name__}: {err}); re-save the library"
            ) from err
        if version > FORMAT_VERSION:
            raise ValueError(
                f"library format {meta['format_version']} is newer than this lerobot_sfm reads ({FORMAT_VERSION}): upgrade"
            )
        try:
            tensors = load_file(str(directory / TENSORS))
        except (OSError, SafetensorError) as err:
            raise ValueError(
                f"{directory / TENSORS} is missing, truncated or corrupt ({err}); download or save it again"
            ) from err
        for key in ("atoms", "width_logits"):
            if key not in tensors:
                raise ValueError(
                    f"{directory / TENSORS} lacks the tensor {key!r}; it is not a complete library"
                )
        atoms, logits = tensors["atoms"], tensors["width_logits"]
        if atoms.dim() != 3 or logits.shape != atoms.shape[:1]:
            raise ValueError(
                f"{directory / TENSORS}: atoms {tuple(atoms.shape)} and width_logits {tuple(logits.shape)} "
                "do not form a (M, C, K) library"
            )
        if tuple(atoms.shape) != shape:
            raise ValueError(
                f"{directory}: the JSON says {shape[0]}x{shape[1]}x{shape[2]} atoms, the tensors hold {tuple(atoms.shape)}"
            )
        if not (torch.isfinite(atoms).all() and torch.isfinite(logits).all()):
            raise ValueError(f"{directory / TENSORS} holds NaN or inf atoms")
        return cls(
            atoms=atoms,
            width_logits=logits,
            alpha=alpha,
            frame=frame,
            scale=scale,
            usage=tensors.get("usage"),
            info=info,
        )

    def push_to_hub(self, repo_id: str, private: bool | None = None, token: str | None = None):
        """Upload the library as its own Hub model repo; returns the commit info.

        Offline, or without credentials, raises ``ConnectionError`` saying so; nothing local is touched.
        """
        with tempfile.TemporaryDirectory() as tmp:
            self.save(tmp)
            return upload_folder(repo_id, tmp, "primitive library", private=private, token=token)


def load_library(source: str | Path) -> PrimitiveLibrary:
    """Load a primitive library from a directory or a Hub repo id."""
    return PrimitiveLibrary.load(source)


def atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)`` then rename over ``path``: readers see the old file or the new one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        # mkstemp makes the file private (0600); give it the mode a plain open() would have had
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def resolve(source: str | Path, files: tuple[str, ...]) -> Path:
    """A local directory as is; otherwise a Hub repo id downloaded (or read from the cache offline)."""
    path = Path(source)
    if path.is_dir():
        return path
    if path.exists() or str(source).startswith((".", "/")) or str(source).count("/") != 1:
        raise ValueError(f"{source!r} is neither a directory nor a Hub repo id of the form <org>/<name>")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HFValidationError, LocalEntryNotFoundError, RepositoryNotFoundError

    try:
        return Path(snapshot_download(repo_id=str(source), allow_patterns=list(files)))
    except (LocalEntryNotFoundError, RepositoryNotFoundError, HFValidationError, OSError) as err:
        offline = os.environ.get("HF_HUB_OFFLINE", "0") not in ("0", "", "false", "False")
        hint = (
            "HF_HUB_OFFLINE is set and the repo is not in the local Hub cache"
            if offline
            else "the Hub could not be reached or the repo does not exist"
        )
        raise ValueError(f"cannot load {source!r}: {hint} ({type(err).__name__}: {err})") from err


def upload_folder(
    repo_id: str,
    folder: str | Path,
    what: str,
    *,
    private: bool | None = None,
    token: str | None = None,
    commit_message: str | None = None,
    **upload_kwargs,
):
    """``create_repo`` + ``upload_folder``; a Hub or network failure becomes a ``ConnectionError`` that
    names the repo and says that the local files are kept. ``upload_kwargs`` go to ``upload_folder``
    (``allow_patterns``, ``revision``, ``create_pr``, ...)."""
    from huggingface_hub import HfApi
    from huggingface_hub.errors import HfHubHTTPError, OfflineModeIsEnabled

    try:
        api = HfApi(token=token)
        repo_id = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
        return api.upload_folder(
            repo_id=repo_id,
            repo_type="model",
            folder_path=str(folder),
            commit_message=commit_message or f"Upload {what}",
            **upload_kwargs,
        )
    except OfflineModeIsEnabled as err:
        raise ConnectionError(
            f"could not push the {what} to {repo_id!r}: HF_HUB_OFFLINE is set, so there is no network. "
            "Unset HF_HUB_OFFLINE and retry; every local file is kept."
        ) from err
    except (HfHubHTTPError, OSError, ValueError) as err:
        raise ConnectionError(
            f"could not push the {what} to {repo_id!r}: the Hub is unreachable or refused the upload "
            f"({type(err).__name__}: {str(err)[:300]}). Check the network and `huggingface-cli login`, then "
            "retry; every local file is kept."
        ) from err


__all__ = ["PrimitiveLibrary", "load_library", "atomic_write", "resolve", "upload_folder"]
