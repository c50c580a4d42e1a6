"""The training loop every entry point shares: AdamW, warm-up then cosine decay, clipping, a bar;
and the moving average of weights a policy can sample with."""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Callable

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

LossFn = Callable[[int], tuple[Tensor, dict[str, Tensor]]]
# fit() warns when the loss of its last steps is this many times the lowest it reached: a run that
# has diverged (its placement encoder, for instance, can collapse into many poor events and not
# recover) still ends with weights, and those are worse than the run's own best.
DIVERGED = 1.5


def loss_rise(history: list[dict[str, float]], window: int = 100) -> tuple[float, float, int]:
    """``(last, best, best_end)``: the mean loss over the last ``window`` steps of ``fit``'s history,
    the lowest mean over any ``window`` consecutive steps, and the step that lowest window ends at.

    Single steps are too noisy to compare (one batch); means over a window are not."""
    losses = [row["loss"] for row in history]
    window = max(1, min(window, len(losses)))
    total = sum(losses[:window])
    best, best_end = total, window - 1
    for end in range(window, len(losses)):
        total += losses[end] - losses[end - window]
        if total < best:
            best, best_end = total, end
    last = sum(losses[-window:])
    return last / window, best / window, best_end


def ema_decay_at(updates: int, max_decay: float, power: float = 0.75) -> float:
    """The moving average's decay at its ``updates``-th update: ``1 - (1 + updates) ** -power``, capped
    at ``max_decay``. 0 at the first update (the average starts as a copy), so early weights, far
    from any optimum, leave it quickly; 0.9975 after 3000 (the warm-up of diffusion_policy's EMA)."""
    if not 0 <= max_decay < 1:
        raise ValueError(f"the moving average's decay must be in [0, 1), got {max_decay}")
    return min(max_decay, 1 - (1 + updates) ** -power)


@torch.no_grad()
def ema_update(average: nn.Module, module: nn.Module, decay: float) -> None:
    """``average <- decay * average + (1 - decay) * module``, parameter by parameter; buffers copied.

    ``average`` is a copy of ``module`` (same parameters in the same order).
    """
    for avg, new in zip(average.parameters(), module.parameters(), strict=True):
        avg.lerp_(new.detach(), 1 - decay)
    for avg, new in zip(average.buffers(), module.buffers(), strict=True):
        avg.copy_(new)


def fit(
    module: nn.Module,
    loss_fn: LossFn,
    steps: int,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    warmup: int = 100,
    clip: float = 1.0,
    progress: bool = True,
    desc: str = "train",
    warn_diverged: bool = True,
    ema_decay: float = 0.0,
    on_step: Callable[[int], None] | None = None,
) -> list[dict[str, float]]:
    """Minimise ``loss_fn(step)`` (a per-sample loss and its parts) for ``steps`` steps.

    Returns one dict per step with the mean loss, its parts and the step's learning rate (``lr``),
    for plots and tests. Warns where the run diverged (:func:`diverged`), unless ``warn_diverged``
    is off (a caller that trains again instead). With ``ema_decay > 0`` a moving average of the
    weights is folded in after every step (:func:`ema_decay_at`, as the policy's) and ``module``
    ends holding it instead of the last step's weights; 0 (the default) trains exactly as before.
    ``on_step(step)`` runs after every optimizer step (0-based), with ``module`` holding that step's
    weights: a place to save snapshots of a long run.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    ema_decay_at(0, ema_decay)  # a decay outside [0, 1) is refused before any step is taken
    average = copy.deepcopy(module).requires_grad_(False) if ema_decay else None
    opt = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=weight_decay)
    warmup = min(warmup, max(steps // 10, 1))

    def schedule(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(steps - warmup, 1)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, schedule)
    history = []
    module.train()
    bar = tqdm(range(steps), desc=desc, disable=not progress, dynamic_ncols=True)
    for step in bar:
        loss, parts = loss_fn(step)
        loss = loss.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(module.parameters(), clip)
        rate = opt.param_groups[0]["lr"]
        opt.step()
        sched.step()
        if average is not None:
            ema_update(average, module, ema_decay_at(step, ema_decay))
        row = {"loss": float(loss.detach())} | {k: float(v.detach().mean()) for k, v in parts.items()}
        row["lr"] = rate
        history.append(row)
        if on_step is not None:
            on_step(step)
        if step % 20 == 0:
            bar.set_postfix(loss=f"{row['loss']:.4f}", rec=f"{row.get('psi_rec', float('nan')):.4f}")
    if average is not None:
        module.load_state_dict(average.state_dict())
    module.eval()
    message = diverged(history) if warn_diverged else None  # a caller that retries checks it itself
    if message:
        warnings.warn(
            f"{desc}: {message}: its final weights are worse than they were; train again with a lower "
            f"learning rate (now {lr:g})",
            RuntimeWarning,
            stacklevel=2,
        )
    return history


def diverged(history: list[dict[str, float]]) -> str | None:
    """What says that the run of ``history`` diverged (its last 100-step mean loss over
    :data:`DIVERGED` times its best), or None. Runs under 100 steps are too noisy to tell."""
    window = min(100, len(history) // 10)
    if window < 10:
        return None
    last, best, best_end = loss_rise(history, window)
    if best > 0 and last > DIVERGED * best:
        return f"the training loss rose from {best:.4g} (mean of the steps up to {best_end}) to {last:.4g}"
    return None
