"""The learning-rate schedule of `livip3d.train`: linear warm-up then cosine annealing.

The paper trains with AdamW at 1e-4 and cosine annealing; ViP3D / DETR3D (the code base it is
built on) add a linear warm-up of 500 iterations from a third of the rate and anneal to 1e-3 of it.
"""
from __future__ import annotations

import math

__all__ = ["learning_rate"]


def learning_rate(step: int, base_lr: float, total_steps: int, warmup_steps: int = 0,
                  warmup_ratio: float = 1.0 / 3.0, min_lr_ratio: float = 1e-3) -> float:
    """The learning rate of 0-based `step`: linear from ``warmup_ratio * base_lr`` to `base_lr`
    over `warmup_steps`, then a cosine from `base_lr` down to ``min_lr_ratio * base_lr`` at
    `total_steps`; it stays there for steps past `total_steps`. A pure function of its arguments,
    so a resumed run follows the same schedule as an uninterrupted one."""
    if base_lr < 0 or total_steps < 1 or warmup_steps < 0:
        raise ValueError(f"need base_lr >= 0, total_steps >= 1, warmup_steps >= 0; got {base_lr}, "
                         f"{total_steps}, {warmup_steps}")
    if step < warmup_steps:
        return base_lr * (warmup_ratio + (1.0 - warmup_ratio) * step / warmup_steps)
    span = max(total_steps - warmup_steps, 1)
    progress = min((step - warmup_steps) / span, 1.0)
    floor = min_lr_ratio * base_lr
    return floor + (base_lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))
