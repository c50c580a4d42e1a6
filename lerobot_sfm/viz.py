"""Pictures of primitives, decompositions, forecasts and generated trajectories (matplotlib, Agg, PNG).

Every ``plot_*`` function takes tensors in physical units or the library's frame and a path, writes
one PNG and returns the path. 2-D trajectories are drawn as paths; other channel counts as one curve
per coordinate over time.

Benchmarks save what they drew (``--save-forecasts``) so a picture can be redrawn, or drawn
differently, without retraining: :func:`save_forecasts` / :func:`save_generation` write one ``.npz``
(numpy arrays plus a JSON ``meta`` string, read back with ``allow_pickle=False``, so loading a file
from elsewhere runs no code), :func:`load_saved` reads it and :func:`plot_saved` draws it
(``sfm plot <file>.npz``). Layout, format version 1:

- ``meta``: JSON ``{"format": "lerobot_sfm.forecasts" | "lerobot_sfm.generation", "format_version",
  "methods": [names], "info": {...}}``;
- forecasts: ``observed`` ``(B, C, T_obs)``, ``future`` ``(B, C, T_pred)``, and ``pred_<i>``
  ``(B, S_i, C, T_pred)`` for ``methods[i]`` (``S_i = 1`` for a deterministic method);
- generation: ``real`` ``(N, C, T_max)`` zero-padded with ``real_len`` ``(N,)``, and ``gen_<i>``,
  ``gen_<i>_len`` the same for ``methods[i]``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import Tensor  # noqa: E402

from .library import atomic_write  # noqa: E402
from .placement import Event  # noqa: E402

FORECASTS_FORMAT = "lerobot_sfm.forecasts"
GENERATION_FORMAT = "lerobot_sfm.generation"
SAVED_VERSION = 1
# method colours: the truth is green and the observed prefix black, so neither is used here
METHOD_COLORS = ("tab:blue", "tab:orange", "tab:purple", "tab:red", "tab:brown", "tab:pink", "tab:olive")


def _colors(n: int):
    cmap = plt.get_cmap("tab20" if n > 10 else "tab10")
    return [cmap(i % cmap.N) for i in range(n)]


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def atom_paths(effective_atoms: Tensor, widths: Tensor, frame: str) -> list[Tensor]:
    """Each atom as a ``(C, wbar_j)`` path: its steps in ``position``, their cumulative sum in ``displacement``."""
    out = []
    for atom, w in zip(effective_atoms, widths.long().tolist(), strict=True):
        seg = atom[:, :w]
        out.append(
            torch.cat([torch.zeros_like(seg[:, :1]), seg.cumsum(-1)], -1) if frame == "displacement" else seg
        )
    return out


def plot_library(
    effective_atoms: Tensor,
    widths: Tensor,
    path: str | Path,
    frame: str = "position",
    usage: Tensor | None = None,
    max_atoms: int = 32,
    title: str = "primitive library",
) -> Path:
    """A grid of atoms, most used first, each drawn from its start (dot) with its length."""
    order = torch.argsort(usage, descending=True) if usage is not None else torch.arange(len(widths))
    order = order[:max_atoms].tolist()
    cols = min(8, len(order))
    rows = (len(order) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(1.8 * cols, 1.8 * rows), squeeze=False)
    paths = atom_paths(effective_atoms.detach(), widths.detach(), frame)
    colors = _colors(len(widths))
    for ax in axes.flat:
        ax.axis("off")
    for ax, j in zip(axes.flat, order, strict=False):
        p = paths[j]
        if p.shape[0] == 2:
            ax.plot(p[0], p[1], "-", color=colors[j], lw=2)
            ax.plot(p[0, :1], p[1, :1], "o", color=colors[j], ms=4)
            ax.set_aspect("equal", "datalim")
        else:
            for c in range(p.shape[0]):
                ax.plot(p[c], lw=1.5)
        label = f"#{j}  len {int(widths[j])}"
        if usage is not None:
            label += f"\nuse {float(usage[j]) / max(float(usage.sum()), 1):.1%}"
        ax.set_title(label, fontsize=7)
    fig.suptitle(title)
    return _save(fig, path)


def plot_decomposition(
    trajectory: Tensor,
    reconstruction: Tensor,
    events: list[Event],
    path: str | Path,
    num_atoms: int,
    title: str = "one trajectory, decomposed into primitives",
) -> Path:
    """The real trajectory (grey) and its synthesis, each segment coloured by the atom that owns it."""
    colors = _colors(num_atoms)
    fig, ax = plt.subplots(figsize=(5, 5) if trajectory.shape[0] == 2 else (8, 3))
    x, r = trajectory.detach(), reconstruction.detach()
    two_d = x.shape[0] == 2
    if two_d:
        ax.plot(x[0], x[1], "-", color="0.7", lw=4, label="demonstration")
    else:
        for c in range(x.shape[0]):
            ax.plot(x[c], "-", color="0.7", lw=3)
    for e in events:
        span = slice(e.onset, e.onset + e.owned)
        seg = r[:, span]
        if two_d:
            ax.plot(seg[0], seg[1], "-", color=colors[e.atom], lw=2)
            ax.plot(seg[0, :1], seg[1, :1], "o", color=colors[e.atom], ms=4)
        else:
            t = torch.arange(e.onset, e.onset + e.owned)
            for c in range(seg.shape[0]):
                ax.plot(t, seg[c], "-", color=colors[e.atom], lw=2)
    handles = [
        plt.Line2D([], [], color=colors[a], lw=2, label=f"atom {a}") for a in sorted({e.atom for e in events})
    ]
    ax.legend(handles=handles[:12], fontsize=7, loc="best")
    if two_d:
        ax.set_aspect("equal", "datalim")
    ax.set_title(title, fontsize=9)
    return _save(fig, path)


def _method_styles(samples: Tensor | dict[str, Tensor], baseline: Tensor | None, baseline_name: str):
    """``[(name, (B, S, C, T), colour)]``: a single tensor is sfm's samples (the original call)."""
    methods = dict(samples) if isinstance(samples, dict) else {"sfm samples": samples}
    if baseline is not None:
        methods[baseline_name] = baseline[:, None] if baseline.dim() == 3 else baseline
    return [
        (name, m.detach().cpu(), METHOD_COLORS[i % len(METHOD_COLORS)])
        for i, (name, m) in enumerate(methods.items())
    ]


def plot_forecasts(
    observed: Tensor,
    future: Tensor,
    samples: Tensor | dict[str, Tensor],
    path: str | Path,
    baseline: Tensor | None = None,
    baseline_name: str = "constant velocity",
    max_panels: int = 6,
    title: str = "forecasts",
    max_channels: int = 4,
    names: list[str] | None = None,
) -> Path:
    """Observed prefix, true future and each method's futures for a few windows.

    A method with one sample per window (deterministic) is drawn as one dashed line, one with many
    as thin translucent lines, so a best-of-K spread and a point forecast read differently.
    2-D windows are drawn as paths (one panel per window); other coordinate counts as curves over
    time, one row per coordinate (the first ``max_channels``), the prefix ending at step 0.

    Args:
        observed: ``(B, C, T_obs)``; future: ``(B, C, T_pred)``.
        samples: ``(B, S, C, T_pred)`` sfm samples, or ``{method: (B, S, C, T_pred)}``.
        baseline: ``(B, C, T_pred)`` or ``(B, 1, C, T_pred)``, drawn as ``baseline_name``.
        names: per-coordinate labels of the curves-over-time layout (default ``coord <i>``).
    """
    observed, future = observed.detach().cpu(), future.detach().cpu()
    methods = _method_styles(samples, baseline, baseline_name)
    n = min(max_panels, observed.shape[0])
    channels = observed.shape[1]
    two_d = channels == 2
    rows = 1 if two_d else min(channels, max_channels)
    fig, axes = plt.subplots(rows, n, figsize=(3 * n, 3 if two_d else 1.6 * rows + 0.6), squeeze=False)
    t_obs = torch.arange(-observed.shape[-1] + 1, 1)
    t_pred = torch.arange(1, future.shape[-1] + 1)
    for i in range(n):
        for r in range(rows):
            ax = axes[r, i]
            for name, pred, color in methods:
                dashed = pred.shape[1] == 1
                style = (
                    {"ls": "--", "lw": 1.2, "alpha": 0.9} if dashed else {"ls": "-", "lw": 0.8, "alpha": 0.3}
                )
                for s in pred[i]:
                    if two_d:
                        ax.plot(s[0], s[1], color=color, **style)
                    else:
                        ax.plot(t_pred, s[r], color=color, **style)
                if i == 0 and r == 0:
                    ax.plot([], [], color=color, ls="--" if dashed else "-", label=name)
            if two_d:
                ax.plot(observed[i, 0], observed[i, 1], "k.-", lw=1.5, label="observed" if i == 0 else None)
                ax.plot(future[i, 0], future[i, 1], "g.-", lw=1.5, label="truth" if i == 0 else None)
                ax.set_aspect("equal", "datalim")
            else:
                ax.plot(t_obs, observed[i, r], "k.-", lw=1.2, ms=3, label="observed" if i == r == 0 else None)
                ax.plot(t_pred, future[i, r], "g.-", lw=1.2, ms=3, label="truth" if i == r == 0 else None)
                if i == 0:
                    ax.set_ylabel(names[r] if names and r < len(names) else f"coord {r}", fontsize=7)
            ax.tick_params(labelsize=6)
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(title)
    return _save(fig, path)


def plot_generated(
    real: list[Tensor],
    generated: dict[str, list[Tensor]],
    path: str | Path,
    max_trajectories: int = 60,
    max_channels: int = 4,
    title: str = "real and generated trajectories",
) -> Path:
    """Real trajectories next to each method's generated ones, on shared axes.

    One column per set (real first). 2-D trajectories are drawn as paths with a dot at the start;
    other coordinate counts as curves over time, one row per coordinate. Trajectories are
    ``(C, T_i)`` tensors of any lengths; at most ``max_trajectories`` per set are drawn (evenly
    spaced through the set, so a sorted set is not cut to one end).
    """
    sets = {"real": real, **generated}
    channels = real[0].shape[0]
    two_d = channels == 2
    rows = 1 if two_d else min(channels, max_channels)
    cols = len(sets)
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(3.2 * cols, 3.2 if two_d else 1.6 * rows + 0.6),
        squeeze=False,
        sharex=True,
        sharey=True if two_d else "row",  # the same limits everywhere: sizes compare at a glance
    )
    for c, (name, trajs) in enumerate(sets.items()):
        color = "0.3" if c == 0 else METHOD_COLORS[(c - 1) % len(METHOD_COLORS)]
        pick = (
            torch.linspace(0, len(trajs) - 1, min(max_trajectories, len(trajs))).long().tolist()
            if trajs
            else []
        )
        for j in pick:
            x = trajs[j].detach().cpu()
            for r in range(rows):
                ax = axes[r, c]
                if two_d:
                    ax.plot(x[0], x[1], "-", color=color, lw=0.8, alpha=0.5)
                    ax.plot(x[0, :1], x[1, :1], ".", color=color, ms=3)
                else:
                    ax.plot(x[r], "-", color=color, lw=0.8, alpha=0.5)
        axes[0, c].set_title(f"{name} ({len(trajs)})", fontsize=8)
        for r in range(rows):
            axes[r, c].tick_params(labelsize=6)
            if two_d:
                axes[r, c].set_aspect("equal", "box")  # "datalim" is refused on shared axes
            elif c == 0:
                axes[r, c].set_ylabel(f"coord {r}", fontsize=7)
    fig.suptitle(title)
    return _save(fig, path)


# ------------------------------------------------------------------------------ saved pictures


def _pad(trajectories: list[Tensor]) -> tuple[np.ndarray, np.ndarray]:
    """``(N, C, T_max)`` zero-padded float32 and ``(N,)`` lengths of ``(C, T_i)`` tensors."""
    lengths = np.array([int(t.shape[-1]) for t in trajectories], dtype=np.int64)
    channels = int(trajectories[0].shape[0]) if trajectories else 0
    out = np.zeros((len(trajectories), channels, int(lengths.max(initial=0))), dtype=np.float32)
    for i, t in enumerate(trajectories):
        out[i, :, : lengths[i]] = t.detach().cpu().numpy()
    return out, lengths


def _write_npz(path: str | Path, meta: dict, arrays: dict[str, np.ndarray]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"meta": np.array(json.dumps(meta)), **arrays}

    def write(tmp) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a bare name
            np.savez_compressed(f, **arrays)

    atomic_write(path, write)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)  # the temporary file was private (mkstemp); a result is not
    return path


def save_forecasts(
    path: str | Path,
    observed: Tensor,
    future: Tensor,
    predictions: dict[str, Tensor],
    info: dict | None = None,
) -> Path:
    """Write a forecasts file (layout in the module docstring); ``predictions`` ``{method: (B, S, C, T_pred)}``.

    A ``(B, C, T_pred)`` prediction is stored as one sample per window.
    """
    arrays = {
        "observed": observed.detach().cpu().float().numpy(),
        "future": future.detach().cpu().float().numpy(),
    }
    for i, p in enumerate(predictions.values()):
        p = p[:, None] if p.dim() == 3 else p
        if p.shape[0] != observed.shape[0] or p.shape[-2:] != future.shape[-2:]:
            raise ValueError(
                f"prediction {i} is {tuple(p.shape)}, expected (B, S, C, T_pred) with B={observed.shape[0]} and "
                f"(C, T_pred)={tuple(future.shape[-2:])}"
            )
        arrays[f"pred_{i}"] = p.detach().cpu().float().numpy()
    meta = {
        "format": FORECASTS_FORMAT,
        "format_version": SAVED_VERSION,
        "methods": list(predictions),
        "info": info or {},
    }
    return _write_npz(path, meta, arrays)


def save_generation(
    path: str | Path, real: list[Tensor], generated: dict[str, list[Tensor]], info: dict | None = None
) -> Path:
    """Write a generation file: real and generated ``(C, T_i)`` trajectories of any lengths."""
    arrays = {}
    arrays["real"], arrays["real_len"] = _pad(real)
    for i, trajs in enumerate(generated.values()):
        arrays[f"gen_{i}"], arrays[f"gen_{i}_len"] = _pad(trajs)
    meta = {
        "format": GENERATION_FORMAT,
        "format_version": SAVED_VERSION,
        "methods": list(generated),
        "info": info or {},
    }
    return _write_npz(path, meta, arrays)


def load_saved(path: str | Path) -> dict:
    """Read a forecasts or generation file back as tensors.

    Returns ``{"kind": "forecasts", "observed", "future", "predictions": {method: tensor}, "info"}`` or
    ``{"kind": "generation", "real": [(C, T_i)], "generated": {method: [(C, T_i)]}, "info"}``; a file
    of another kind, or a damaged one, raises ``ValueError`` saying which.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
        kind = {FORECASTS_FORMAT: "forecasts", GENERATION_FORMAT: "generation"}.get(meta.get("format"))
        if kind is None:
            raise ValueError(f"format is {meta.get('format')!r}")
        if int(meta.get("format_version", 0)) > SAVED_VERSION:
            raise ValueError(f"format version {meta['format_version']} is newer than {SAVED_VERSION}")
        methods = list(meta["methods"])

        def unpad(key: str) -> list[Tensor]:
            data, lengths = arrays[key], arrays[f"{key}_len"]
            return [torch.from_numpy(data[i, :, : int(n)].copy()) for i, n in enumerate(lengths)]

        if kind == "forecasts":
            return {
                "kind": kind,
                "observed": torch.from_numpy(arrays["observed"]),
                "future": torch.from_numpy(arrays["future"]),
                "predictions": {m: torch.from_numpy(arrays[f"pred_{i}"]) for i, m in enumerate(methods)},
                "info": meta.get("info") or {},
            }
        return {
            "kind": kind,
            "real": unpad("real"),
            "generated": {m: unpad(f"gen_{i}") for i, m in enumerate(methods)},
            "info": meta.get("info") or {},
        }
    except (OSError, ValueError, KeyError, TypeError, AttributeError, json.JSONDecodeError) as err:
        raise ValueError(
            f"{path} is not a readable lerobot_sfm forecasts/generation file ({type(err).__name__}: {err}); "
            "write one with a benchmark's --save-forecasts"
        ) from err


def plot_saved(
    source: str | Path | dict,
    path: str | Path,
    max_panels: int = 6,
    methods: list[str] | None = None,
    labels: list[str] | None = None,
) -> Path:
    """Draw a file of :func:`save_forecasts` (forecasts picture) or :func:`save_generation` (real vs
    generated); ``source`` is the file or what :func:`load_saved` returned for it. ``methods`` picks
    which of the saved sets to draw, in that order (default: all), ``labels`` renames them."""
    saved = source if isinstance(source, dict) else load_saved(source)
    title = saved["info"].get("title")
    sets = saved["generated" if saved["kind"] == "generation" else "predictions"]
    if methods:
        unknown = [m for m in methods if m not in sets]
        if unknown:
            raise ValueError(f"{unknown} are not in this file; it holds {list(sets)}")
        sets = {m: sets[m] for m in methods}
    if labels:
        if len(labels) != len(sets):
            raise ValueError(
                f"{len(labels)} labels for {len(sets)} sets {list(sets)}: give one label per set"
            )
        sets = dict(zip(labels, sets.values(), strict=True))
    if saved["kind"] == "generation":
        return plot_generated(saved["real"], sets, path, title=title or "real and generated trajectories")
    observed = saved["observed"]
    pick = torch.linspace(0, len(observed) - 1, min(max_panels, len(observed))).long()
    predictions = {m: p[pick] for m, p in sets.items()}
    return plot_forecasts(
        observed[pick],
        saved["future"][pick],
        predictions,
        path,
        max_panels=max_panels,
        title=title or "forecasts",
    )


def plot_losses(
    history: list[dict[str, float]],
    path: str | Path,
    keys: tuple[str, ...] = ("loss", "psi_rec", "flow"),
    smooth: int = 1,
) -> Path:
    """Training curves of the given loss parts (those the history has), each a running mean over
    ``smooth`` steps: one batch's loss is noisy, and a run that diverges shows as a step up."""
    fig, ax = plt.subplots(figsize=(5, 3))
    n = max(1, min(smooth, len(history)))
    for k in (k for k in keys if k in history[0]):
        curve = np.convolve([h[k] for h in history], np.ones(n) / n, mode="valid")
        ax.plot(np.arange(n - 1, len(history)), curve, label=k, lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("step" if n == 1 else f"step (mean of the last {n})")
    ax.legend(fontsize=7)
    return _save(fig, path)
