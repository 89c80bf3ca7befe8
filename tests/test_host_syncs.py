"""Host synchronizations of the model, counted on the CPU: the data-dependent calls a GPU has to
wait for (``.item()`` / ``bool()`` / ``int()`` on a tensor, ``nonzero``, boolean-mask indexing),
seen through a dispatch mode; on CUDA each of them is a sync. docs/design.md §12.5 lists them:
one per frame at inference and three in a training step that show here, plus one device-to-host
copy each (the birth suppression's, the cost matrix's), which a CPU run cannot see."""
from __future__ import annotations

import torch

from helpers import CountSyncs
from livip3d.data import make_scene, tiny_config
from livip3d.models import build_model, clip_loss


def _scene(num_frames=3):
    torch.manual_seed(0)
    return make_scene(tiny_config(num_frames=num_frames, image_size=(48, 80)), seed=0).frames[:num_frames]


def test_inference_syncs_once_per_frame():
    frames = _scene()
    model = build_model("tiny", backend="fused").eval()
    with torch.no_grad():
        model(frames)  # the first call builds caches
        with CountSyncs() as mode:
            model(frames)
    assert sum(mode.calls.values()) <= 1 * len(frames), mode.calls
    assert mode.calls["boolean-mask indexing"] == 0, mode.calls


def test_training_step_syncs_three_times_per_frame():
    frames = _scene()
    model = build_model("tiny", backend="fused").train()
    with CountSyncs() as mode:
        clip_loss(model(frames), frames, model.pc_range)["total"].backward()
    assert sum(mode.calls.values()) <= 3 * len(frames), mode.calls
    assert mode.calls["boolean-mask indexing"] == 0, mode.calls


def test_inference_with_a_track_capacity_syncs_once_per_clip():
    """With fixed track slots (and the score rule alone for births) no frame waits for the host:
    the one sync left is the clip's count of refused births, read after its last frame."""
    frames = _scene()
    model = build_model("tiny", backend="fused", track_capacity=64, birth_nms_radius=0.0).eval()
    with torch.no_grad():
        model(frames)
        with CountSyncs() as mode:
            model(frames)
    assert sum(mode.calls.values()) <= 1, mode.calls
