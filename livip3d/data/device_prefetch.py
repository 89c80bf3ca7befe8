"""Frames onto the GPU ahead of the model (docs/design.md §12.9): each frame's host-to-device copy
runs from pinned memory on a side stream while the model works on the frame before it.

A paper frame is ~110 MB (six 900 x 1600 float32 images and ~270k points): ~4-9 ms of PCIe
transfer, a large part of a frame's budget if the model waits for it.
"""
from __future__ import annotations

import collections
import dataclasses
from typing import Iterable, Iterator

import torch

from .scenes import Frame

__all__ = ["FramePrefetcher"]


class FramePrefetcher:
    """Iterates `frames` (`Frame` s on the CPU, e.g. a clip's or a DataLoader's) as frames on
    `device`, each one's copy issued before the frame ahead of it is handed out.

    On CUDA, a frame's tensors are copied with ``non_blocking=True`` on a side stream, from pinned
    (page-locked) memory, so that neither the host nor the model's stream waits for the transfer:
    the stream that takes a frame waits for its copy only when it reaches it (an event), and the
    frame's tensors are recorded as used by that stream, so that the caching allocator does not
    hand their memory out again while the model still reads it. Tensors that are not pinned are
    pinned here, which costs host time (a memcpy); a DataLoader with ``pin_memory=True`` pins in
    its own thread instead. `image_size` stays on the CPU (as `Frame.to` leaves it). On the CPU,
    or for a frame already on `device`, this is `Frame.to`.

    Args:
        frames: an iterable of `Frame`.
        device: where the frames go.
        depth: frames whose copies are in flight ahead of the one handed out (>= 1).
    """

    def __init__(self, frames: Iterable[Frame], device: torch.device | str, depth: int = 1) -> None:
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
            raise ValueError(f"depth must be an int >= 1, got {depth!r}")
        self.frames, self.device, self.depth = frames, torch.device(device), depth
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        self._stream = torch.cuda.Stream(self.device) if self.device.type == "cuda" else None

    def _issue(self, frame: Frame) -> tuple[Frame, torch.cuda.Event | None]:
        if self._stream is None:
            return frame.to(self.device), None
        tensors = [v for v in vars(frame).values() if isinstance(v, torch.Tensor)]
        if any(t.is_cuda for t in tensors):  # made on the GPU by work queued before: wait for it
            self._stream.wait_stream(torch.cuda.current_stream(self.device))
        moved = {}
        with torch.cuda.stream(self._stream):
            for field in dataclasses.fields(frame):
                value = getattr(frame, field.name)
                if isinstance(value, torch.Tensor) and field.name != "image_size" and value.device != self.device:
                    host = value if value.is_pinned() or value.device.type != "cpu" else value.pin_memory()
                    moved[field.name] = host.to(self.device, non_blocking=True)
            event = torch.cuda.Event()
            event.record(self._stream)
        return dataclasses.replace(frame, **moved), event

    def __iter__(self) -> Iterator[Frame]:
        source = iter(self.frames)
        pending: collections.deque = collections.deque()

        def issue_next() -> None:
            frame = next(source, None)
            if frame is not None:
                pending.append(self._issue(frame))

        for _ in range(self.depth):
            issue_next()
        while pending:
            frame, event = pending.popleft()
            issue_next()  # the next copy runs while this frame is processed
            if event is not None:
                consumer = torch.cuda.current_stream(self.device)
                consumer.wait_event(event)
                for field in dataclasses.fields(frame):
                    value = getattr(frame, field.name)
                    if isinstance(value, torch.Tensor) and value.device == self.device:
                        value.record_stream(consumer)
            yield frame
