"""The tiny model must learn from its sensors, not only priors: fitted on a few different scenes,
it detects their agents (mAP over all queries; about 0.6 against 0.2) far better with LiDAR and cameras than a copy
trained with the sensors zeroed (which sees the same input for every scene, so it can only spread
its queries over the union of the scenes' agents with the same scores everywhere), and zeroing the
sensors of the trained model destroys what it learned. (A matched-centre error would not do: the
blind model's queries can sit on every scene's agents at once.) Seeded, CPU, one thread, < 1 min."""
import dataclasses

import pytest
import torch

from livip3d.data.scenes import make_scene, tiny_config
from livip3d.evaluate import ground_truth
from livip3d.metrics import end_to_end_metrics
from livip3d.models import build_model, clip_loss, detections

SCENES = (0, 1)
STEPS = 100


@pytest.fixture(scope="module")
def frames():
    config = tiny_config(azimuth_steps=120, num_sweeps=4)
    return [make_scene(config, seed=seed).frames[0] for seed in SCENES]


def _blind(frame):
    return dataclasses.replace(frame, points=frame.points[:0], images=torch.zeros_like(frame.images))


def _map(model, frames) -> float:
    """Detection mAP of every query (no tracking thresholds) on `frames`, each a one-frame clip.
    BatchNorm keeps batch statistics (train mode): a few dozen steps leave the running ones unfit."""
    predictions, truths = [], []
    with torch.no_grad():
        for frame in frames:
            out = model([frame], use_ground_truth=False)[0]
            predictions.append(detections(out, tracks_only=False))
            truths.append(ground_truth(frame))
    return float(end_to_end_metrics(predictions, truths)["mAP"])


def _fit(frames, blind: bool):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        model = build_model("tiny", num_queries=16).train()
        optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.01)
        for step in range(STEPS):
            frame = frames[step % len(frames)]
            frame = _blind(frame) if blind else frame
            model.set_training_step(step)
            loss = clip_loss(model([frame]), [frame], model.pc_range)["total"]
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
            optimizer.step()
        return model
    finally:
        torch.set_num_threads(threads)


def test_tiny_model_learns_from_sensors(frames):
    torch.manual_seed(0)
    untrained = _map(build_model("tiny", num_queries=16).train(), frames)
    seeing = _fit(frames, blind=False)
    blind = _fit(frames, blind=True)
    with_sensors = _map(seeing, frames)
    trained_blind = _map(blind, [_blind(f) for f in frames])
    zeroed_after = _map(seeing, [_blind(f) for f in frames])
    report = dict(untrained=untrained, with_sensors=with_sensors, trained_blind=trained_blind,
                  zeroed_after_training=zeroed_after)
    assert with_sensors > 0.4 and with_sensors > untrained + 0.3, report
    assert with_sensors > 1.8 * trained_blind, report
    assert with_sensors > 3 * zeroed_after, report
