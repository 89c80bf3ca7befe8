"""livip3d.data.FramePrefetcher: frames onto the device ahead of the model, each one's copy issued
before the frame ahead of it is handed out; the same frames as Frame.to."""
from __future__ import annotations

import pytest
import torch

from helpers import devices
from livip3d.data import FramePrefetcher, make_scene, tiny_config


@pytest.fixture(scope="module")
def frames():
    return make_scene(tiny_config(num_frames=3, image_size=(48, 80)), seed=0).frames


def _equal(a, b):
    for name, value in vars(a).items():
        other = getattr(b, name)
        if isinstance(value, torch.Tensor):
            assert value.device == other.device, name
            assert torch.equal(value.cpu(), other.cpu()), name
        else:
            assert value == other, name


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("depth", [1, 2, 5])
def test_same_frames_as_frame_to(frames, device, depth):
    got = list(FramePrefetcher(frames, device, depth=depth))
    assert len(got) == len(frames)
    for a, b in zip(got, frames):
        _equal(a, b.to(device))
        assert a.image_size.device.type == "cpu"


def test_the_next_copy_is_issued_before_a_frame_is_handed_out(frames):
    pulled = []

    def source():
        for index, frame in enumerate(frames):
            pulled.append(index)
            yield frame

    for index, _ in enumerate(FramePrefetcher(source(), "cpu", depth=1)):
        assert pulled == list(range(min(index + 2, len(frames))))  # this one and the next


def test_bad_depth(frames):
    for depth in (0, -1, 1.0, True):
        with pytest.raises(ValueError, match="depth"):
            FramePrefetcher(frames, "cpu", depth=depth)


@pytest.mark.cuda
def test_cuda_copies_on_a_side_stream_from_pinned_memory(frames):
    """The model's stream waits for a frame's copy only when it takes the frame; each frame holds
    its own host values, pinned or not, also when the model's stream is slow (a long kernel
    queued before each frame is read) and the frames before it were freed: their memory is not
    handed to a later copy while a read of it is still queued."""
    base = frames[0]
    frames = [type(base)(**{**vars(base), "images": base.images * (i + 1), "points": base.points + i})
              for i in range(8)]
    frames[1] = type(base)(**{**vars(frames[1]), "points": frames[1].points.pin_memory()})
    model_stream = torch.cuda.Stream()
    busy = torch.randn(2048, 2048, device="cuda")
    with torch.cuda.stream(model_stream):
        prefetcher = FramePrefetcher(frames, "cuda", depth=2)
        assert prefetcher._stream != model_stream
        totals = []
        for frame in prefetcher:
            assert frame.images.is_cuda and frame.points.is_cuda
            for _ in range(20):
                busy = busy @ busy / 2048  # keeps the model's stream behind the copies
            totals.append((frame.images.double().sum(), frame.points.double().sum()))
            del frame  # freed while its reads are still queued
    torch.cuda.synchronize()
    for (images, points), host in zip(totals, frames):
        assert float(images) == float(host.images.double().sum()) and float(points) == float(host.points.double().sum())
