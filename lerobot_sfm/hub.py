"""Hub artifacts of the SFM policy: the model card (with the primitive library picture and eval numbers)
and uploads whose failures say what happened and that the local files are kept.

Uploads go through :func:`lerobot_sfm.library.upload_folder`. The card is plain Markdown with a YAML header
(``huggingface_hub.ModelCard.validate`` posts to the Hub, so it is not called when saving).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

LIBRARY_DIR = "primitive_library"
LIBRARY_PNG = "primitive_library.png"
CARD = "README.md"
EVAL_INFO = "eval_info.json"
UPLOAD_PATTERNS = ["*.safetensors", "*.json", "*.yaml", "*.md", "*.png"]


def read_eval_info(source: str | Path | dict | None) -> dict | None:
    """``overall`` numbers of a ``lerobot-eval`` ``eval_info.json`` (a path, a folder holding it, or a dict)."""
    if source is None:
        return None
    if isinstance(source, dict):
        info = source
    else:
        path = Path(source)
        if path.is_dir():
            path = path / EVAL_INFO
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} does not exist: pass the eval_info.json written by lerobot-eval --output_dir"
            )
        try:
            info = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not valid JSON ({err})") from err
    overall = info.get("overall", info)
    if not isinstance(overall, dict):
        raise ValueError(
            f"eval info must be a dict (lerobot-eval's eval_info.json or its 'overall'), got {type(overall)}"
        )
    return {
        k: v for k, v in overall.items() if isinstance(v, int | float | str) and not k.startswith("video")
    }


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def policy_card(
    config,
    library_info: dict,
    eval_info: dict | None = None,
    repo_id: str | None = None,
    library_png: str | None = LIBRARY_PNG,
) -> str:
    """Markdown model card of an SFM policy."""
    dataset = library_info.get("dataset_repo_id")
    header = ["---", "library_name: lerobot", "pipeline_tag: robotics", "license: apache-2.0"]
    header += ["tags:", "- robotics", "- lerobot", "- sfm", "- motion-primitives"]
    if dataset:
        header += ["datasets:", f"- {dataset}"]
    header += ["---", ""]
    name = repo_id or "<repo id or directory>"
    lines = [
        "# SFM policy (Sparse Compositional Flow Matching)",
        "",
        f"Action chunks of {config.chunk_size} steps composed from a dictionary of {config.num_atoms} motion "
        f"primitives (at most {config.max_atom_len} steps each), placed by a flow conditioned on the last "
        f"{config.n_obs_steps} observations; {config.n_action_steps} actions run per chunk. "
        f"Actions are composed {library_info.get('action_frame', config.action_frame)} to the current state, "
        "in normalized units.",
        "",
        f"Trained on: `{dataset}`." if dataset else "Training dataset: not recorded.",
        "",
        "## Features",
        "",
        "| feature | type | shape |",
        "|---|---|---|",
    ]
    for group in ("input", "output"):
        for key, ft in library_info.get("features", {}).get(group, {}).items():
            lines.append(f"| `{key}` | {ft['type']} | {tuple(ft['shape'])} |")
    lines += ["", "## Evaluation", ""]
    if eval_info:
        lines += ["| metric | value |", "|---|---|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in eval_info.items()]
    else:
        lines.append("No evaluation numbers were given for this checkpoint.")
    lines += ["", "## Primitive library", ""]
    if library_png:
        lines += [f"![primitive library]({library_png})", ""]
    lines += [
        f"The atoms are also saved on their own in `{LIBRARY_DIR}/` (`library.safetensors`, `library.json`):",
        "",
        "```python",
        "from lerobot_sfm.library import load_library",
        f'lib = load_library("<this checkpoint folder>/{LIBRARY_DIR}")  # or the library\'s own repo id',
        "```",
        "",
        "Start a new policy from them with `--policy.init_library=<directory or repo id>`.",
        "",
        "## Use",
        "",
        "```python",
        "import lerobot_policy_sfm  # registers the 'sfm' policy type",
        "from lerobot_policy_sfm import SFMPolicy",
        f'policy = SFMPolicy.from_pretrained("{name}")',
        "```",
        "",
        f"Evaluate: `lerobot-eval --policy.path={name} --env.type=pusht --eval.use_async_envs=false`.",
        "",
    ]
    return "\n".join(header + lines)


__all__ = ["policy_card", "read_eval_info", "LIBRARY_DIR", "LIBRARY_PNG"]
