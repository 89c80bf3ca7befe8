"""livip3d.training helpers on the field's libraries: the LR schedule (torch's SequentialLR of
LinearLR and CosineAnnealingLR) against the closed form it replaced, the tqdm progress bar on an
80-column terminal, and the DataLoader scene prefetch (order, the global RNG left alone)."""
from __future__ import annotations

import io
import math

import pytest
import torch

from livip3d.training.prefetch import prefetched
from livip3d.training.progress import ProgressBar
from livip3d.training.schedule import LRSchedule, learning_rate, warmup_cosine


def closed_form(step, base_lr, total_steps, warmup_steps=0, warmup_ratio=1 / 3, min_lr_ratio=1e-3):
    """The schedule livip3d.train used before torch's schedulers, written out."""
    if step < warmup_steps:
        return base_lr * (warmup_ratio + (1.0 - warmup_ratio) * step / warmup_steps)
    span = max(total_steps - warmup_steps, 1)
    progress = min((step - warmup_steps) / span, 1.0)
    floor = min_lr_ratio * base_lr
    return floor + (base_lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


@pytest.mark.parametrize("base_lr, total, warmup", [(1e-3, 2400, 240), (1e-3, 5000, 500), (1e-4, 20000, 500),
                                                    (2e-3, 4, 0), (1e-3, 5, 10), (1e-3, 1, 0), (1.0, 100, 10)])
def test_schedule_equals_the_closed_form(base_lr, total, warmup):
    schedule = LRSchedule(base_lr, total, warmup)
    steps = range(max(total, warmup) + 30)
    worst = max(abs(schedule(s) - closed_form(s, base_lr, total, warmup)) for s in steps)
    assert worst <= 1e-14 * base_lr  # 3e-18 at most for the lr 1e-3 runs
    end = max(total, warmup + 1)  # the cosine's last step, then the floor for ever
    assert schedule(end + 1000) == schedule(end) == pytest.approx(1e-3 * base_lr, rel=1e-12)
    if warmup:
        assert schedule(0) == pytest.approx(base_lr / 3, rel=1e-15) and schedule(warmup) == base_lr


def test_schedule_is_torchs_sequential_lr_and_replays_bitwise():
    # the rates are those torch's scheduler writes into a real optimizer stepped alongside
    model = torch.nn.Linear(2, 1)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    scheduler = warmup_cosine(optimizer, 300, 30)
    assert isinstance(scheduler, torch.optim.lr_scheduler.SequentialLR)
    schedule = LRSchedule(1e-3, 300, 30)
    for step in range(300):
        assert optimizer.param_groups[0]["lr"] == schedule(step) == learning_rate(step, 1e-3, 300, 30)
        model(torch.ones(1, 2)).sum().backward()
        optimizer.step()
        scheduler.step()
    # a fresh schedule (a resumed run) gives the same bits at any step, in any order
    fresh = LRSchedule(1e-3, 300, 30)
    assert [fresh(s) for s in (250, 3, 120)] == [schedule(s) for s in (250, 3, 120)]
    with pytest.raises(ValueError):
        learning_rate(0, -1.0, 10)


def test_progress_line_fits_80_columns_with_eta():
    bar = ProgressBar(24000, start=12000, stream=io.StringIO())
    meter = bar.line(18000, loss=1.23456, lr=0.00091234)
    assert meter.startswith("step 18000/24000") and "ETA" in meter and "it/s" in meter and "loss 1.235" in meter
    from tqdm import tqdm

    from livip3d.training.progress import _BAR_FORMAT

    # the terminal form: tqdm fits the bar to 80 columns and the ETA stays on screen
    line = tqdm.format_meter(18000, 24000, 600.0, ncols=80, bar_format=_BAR_FORMAT, initial=12000,
                             postfix="loss 1.235 lr 0.0009123")
    assert len(line) <= 80 and "ETA 10:00" in line and "10.00it/s" in line


def _key_and_draw(key: int) -> tuple[int, float]:
    return key, float(torch.rand(()))


def test_dataloader_prefetch_keeps_order_and_the_global_rng():
    torch.manual_seed(7)
    expected = torch.rand(3)
    torch.manual_seed(7)
    items = list(prefetched(_key_and_draw, range(10), 3, process=True))
    assert [key for key, _ in items] == list(range(10))
    assert torch.equal(torch.rand(3), expected)  # the worker's seed was not drawn from the global RNG
