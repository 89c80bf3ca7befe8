"""The learning-rate schedule of `livip3d.train`: linear warm-up then cosine annealing, as torch's
``SequentialLR(LinearLR, CosineAnnealingLR)``.

The paper trains with AdamW at 1e-4 and cosine annealing; ViP3D / DETR3D (the code base it is
built on) add a linear warm-up of 500 iterations from a third of the rate and anneal to 1e-3 of it.

The rates come from torch's schedulers stepped on a stand-in optimizer, one step per training
step, so they are the very floats those schedulers would write into the training optimizer; the
training loop copies them in. A resumed run replays the schedule from step 0 (microseconds per
step), so it gets the same floats as an uninterrupted run without any scheduler state in the
checkpoint.
"""
from __future__ import annotations

import functools

import torch
from torch.optim.lr_scheduler import CosineAnnealingLR, LinearLR, LRScheduler, SequentialLR

__all__ = ["learning_rate", "LRSchedule", "warmup_cosine"]


def warmup_cosine(optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int = 0,
                  warmup_ratio: float = 1.0 / 3.0, min_lr_ratio: float = 1e-3) -> LRScheduler:
    """torch's ``SequentialLR(LinearLR, CosineAnnealingLR)`` of this schedule on `optimizer`
    (call ``.step()`` once per training step; its rate is the optimizer's ``lr`` at creation).

    Linear from ``warmup_ratio * lr`` over `warmup_steps` (no warm-up with 0), then a cosine from
    ``lr`` down to ``min_lr_ratio * lr`` after ``max(total_steps - warmup_steps, 1)`` more
    steps. Unlike `LRSchedule`, stepping it past the end follows the cosine back up (torch's
    behaviour): stop stepping at the end to hold the last rate.
    """
    if total_steps < 1 or warmup_steps < 0 or not 0 < warmup_ratio <= 1 or min_lr_ratio < 0:
        raise ValueError(f"need total_steps >= 1, warmup_steps >= 0, 0 < warmup_ratio <= 1 and min_lr_ratio >= 0; "
                         f"got {total_steps}, {warmup_steps}, {warmup_ratio}, {min_lr_ratio}")
    base_lr = optimizer.param_groups[0]["lr"]
    cosine = CosineAnnealingLR(optimizer, T_max=max(total_steps - warmup_steps, 1), eta_min=min_lr_ratio * base_lr)
    if warmup_steps == 0:
        return cosine
    warmup = LinearLR(optimizer, start_factor=warmup_ratio, end_factor=1.0, total_iters=warmup_steps)
    return SequentialLR(optimizer, [warmup, cosine], milestones=[warmup_steps])


class LRSchedule:
    """The learning rate of every 0-based step: `warmup_cosine` stepped on a stand-in optimizer.

    ``schedule(step)`` is the rate that step trains with; steps past the end of the cosine
    (``warmup_steps + max(total_steps - warmup_steps, 1)``) keep the last rate,
    ``min_lr_ratio * base_lr``. Rates are computed once, in order, and kept.

    Example::

        >>> schedule = LRSchedule(1e-3, total_steps=100, warmup_steps=10)
        >>> round(schedule(0), 12), schedule(10), round(schedule(100), 12)
        (0.000333333333, 0.001, 1e-06)
    """

    def __init__(self, base_lr: float, total_steps: int, warmup_steps: int = 0, warmup_ratio: float = 1.0 / 3.0,
                 min_lr_ratio: float = 1e-3) -> None:
        if base_lr < 0 or total_steps < 1 or warmup_steps < 0:
            raise ValueError(f"need base_lr >= 0, total_steps >= 1, warmup_steps >= 0; got {base_lr}, "
                             f"{total_steps}, {warmup_steps}")
        self._optimizer = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=float(base_lr))
        self._scheduler = warmup_cosine(self._optimizer, total_steps, warmup_steps, warmup_ratio, min_lr_ratio)
        self._optimizer.step()  # a no-op (no gradient); torch warns on a scheduler step before any
        self.last_step = warmup_steps + max(total_steps - warmup_steps, 1)
        self._rates = [self._rate()]

    def _rate(self) -> float:
        return float(self._optimizer.param_groups[0]["lr"])

    def __call__(self, step: int) -> float:
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        step = min(int(step), self.last_step)
        while len(self._rates) <= step:
            self._scheduler.step()
            self._rates.append(self._rate())
        return self._rates[step]


@functools.lru_cache(maxsize=16)
def _schedule(base_lr: float, total_steps: int, warmup_steps: int, warmup_ratio: float,
              min_lr_ratio: float) -> LRSchedule:
    return LRSchedule(base_lr, total_steps, warmup_steps, warmup_ratio, min_lr_ratio)


def learning_rate(step: int, base_lr: float, total_steps: int, warmup_steps: int = 0,
                  warmup_ratio: float = 1.0 / 3.0, min_lr_ratio: float = 1e-3) -> float:
    """The learning rate of 0-based `step`: linear from ``warmup_ratio * base_lr`` to `base_lr`
    over `warmup_steps`, then a cosine from `base_lr` down to ``min_lr_ratio * base_lr`` at
    `total_steps`; it stays there for steps past `total_steps`. A pure function of its arguments
    (an `LRSchedule`, kept per argument set), so a resumed run follows the same schedule as an
    uninterrupted one, to the bit. Within 1e-14 * base_lr of the closed forms
    ``base_lr * (warmup_ratio + (1 - warmup_ratio) * step / warmup_steps)`` and
    ``floor + (base_lr - floor) * (1 + cos(pi * (step - warmup_steps) / span)) / 2`` (torch's
    schedulers update the rate step by step: 3e-18 at most at base_lr 1e-3 over 5000 steps)."""
    return _schedule(float(base_lr), int(total_steps), int(warmup_steps), float(warmup_ratio),
                     float(min_lr_ratio))(step)
