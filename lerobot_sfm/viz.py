"""Pictures of primitives, decompositions and forecasts (matplotlib, Agg backend, PNG files).

Every function takes tensors in physical units or the library's frame and a path, writes one PNG
and returns the path. 2-D trajectories are drawn as paths; other channel counts as one curve per
coordinate over time.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torch import Tensor  # noqa: E402

from .placement import Event  # noqa: E402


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


def plot_forecasts(
    observed: Tensor,
    future: Tensor,
    samples: Tensor,
    path: str | Path,
    baseline: Tensor | None = None,
    baseline_name: str = "constant velocity",
    max_panels: int = 6,
    title: str = "forecasts",
) -> Path:
    """Observed prefix, true future and sampled futures for a few windows (2-D).

    Args:
        observed: ``(B, 2, T_obs)``; future: ``(B, 2, T_pred)``; samples: ``(B, S, 2, T_pred)``.
    """
    n = min(max_panels, observed.shape[0])
    fig, axes = plt.subplots(1, n, figsize=(3 * n, 3), squeeze=False)
    for i, ax in enumerate(axes[0]):
        for s in samples[i]:
            ax.plot(s[0], s[1], "-", color="tab:blue", alpha=0.35, lw=1)
        ax.plot(observed[i, 0], observed[i, 1], "k.-", lw=1.5, label="observed")
        ax.plot(future[i, 0], future[i, 1], "g.-", lw=1.5, label="truth")
        if baseline is not None:
            ax.plot(baseline[i, 0], baseline[i, 1], "--", color="tab:red", lw=1.2, label=baseline_name)
        ax.plot([], [], "-", color="tab:blue", label="sfm samples")
        ax.set_aspect("equal", "datalim")
        ax.tick_params(labelsize=6)
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(title)
    return _save(fig, path)


def plot_losses(
    history: list[dict[str, float]], path: str | Path, keys: tuple[str, ...] = ("loss", "psi_rec", "flow")
) -> Path:
    """Training curves of the given loss parts."""
    fig, ax = plt.subplots(figsize=(5, 3))
    for k in keys:
        ax.plot([h[k] for h in history], label=k, lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.legend(fontsize=7)
    return _save(fig, path)
