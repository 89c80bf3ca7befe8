"""Synthetic scenes generated ahead of the training loop, in a background thread or process (a
`torch.utils.data.DataLoader` worker over an `IterableDataset` of the keys).

Scene generation is numpy and Python work (about 0.1 s per tiny scene on this CPU). A thread
makes the next scenes while the model trains on the current one, but it shares the GIL with the
training loop: the tiny model's step is mostly short torch calls dispatched from Python, and a
thread generating scenes without pause slowed a 2-frame tiny step from 0.18 s to 0.43 s on this
2-core machine (a process beside it: 0.18 s). ``process=True`` generates in one DataLoader worker
process instead (forked where the platform can; one torch thread);
`make` must then be picklable (a module-level function or
a `functools.partial` of one). The scenes depend only on their keys (seeds), so neither the
thread nor the process ever changes what is trained on.
"""
from __future__ import annotations

import multiprocessing
import queue
import threading
from typing import Callable, Iterable, Iterator, TypeVar

import torch
from torch.utils.data import DataLoader, IterableDataset

__all__ = ["prefetched", "first_frames"]

T = TypeVar("T")
_DONE = object()


def prefetched(make: Callable[[int], T], keys: Iterable[int], depth: int = 2, process: bool = False) -> Iterator[T]:
    """``make(key)`` for every key in order, computed up to `depth` keys ahead in a daemon thread,
    or in one DataLoader worker process with ``process=True`` (``depth <= 0``: computed in the
    caller's thread). An exception in `make` is re-raised in the consumer at the item where it happened."""
    keys = list(keys)
    if depth <= 0:
        for key in keys:
            yield make(key)
        return
    if process:
        yield from _in_process(make, keys, depth)
        return
    items: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work() -> None:
        for key in keys:
            if stop.is_set():
                return
            try:
                item = (make(key), None)
            except BaseException as error:  # handed to the consumer
                item = (None, error)
            while not stop.is_set():
                try:
                    items.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if item[1] is not None:
                return
        while not stop.is_set():
            try:
                items.put((_DONE, None), timeout=0.1)
                return
            except queue.Full:
                continue

    thread = threading.Thread(target=work, name="livip3d-scene-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            value, error = items.get()
            if error is not None:
                raise error
            if value is _DONE:
                return
            yield value
    finally:
        stop.set()


class _Keyed(IterableDataset):
    """``make(key)`` for every key, in order: what the DataLoader's one worker iterates."""

    def __init__(self, make: Callable[[int], T], keys: list) -> None:
        self.make, self.keys = make, keys

    def __iter__(self) -> Iterator[T]:
        for key in self.keys:
            yield self.make(key)


def _as_is(item):
    return item


def _in_process(make: Callable[[int], T], keys: list, depth: int) -> Iterator[T]:
    """`prefetched` in one DataLoader worker process: `depth` items made ahead, results in order."""
    if not keys:
        return
    # fork where there is one (DataLoader's default on Linux; the worker runs numpy and builds
    # tensors, with one torch thread); spawn elsewhere (then `make`'s module is imported). The
    # loader's own generator keeps DataLoader from drawing its worker seed from the global torch
    # RNG, which the training loop's dropout reads: the training stays bitwise the same.
    methods = multiprocessing.get_all_start_methods()
    loader = DataLoader(_Keyed(make, keys), batch_size=None, num_workers=1, prefetch_factor=depth,
                        collate_fn=_as_is, multiprocessing_context="fork" if "fork" in methods else "spawn",
                        generator=torch.Generator())
    iterator = iter(loader)
    try:
        yield from iterator  # a worker's exception is re-raised here, at its item
    finally:
        shutdown = getattr(iterator, "_shutdown_workers", None)
        if shutdown is not None:
            shutdown()
        del iterator


def first_frames(scenes, length: int, seed: int) -> list:
    """The first `length` key frames (at most the scene's) of the synthetic scene of `seed` under
    scene config `scenes`: a training clip, as a picklable callable for ``process=True``
    (``functools.partial(first_frames, scenes, length)``)."""
    from ..data.scenes import clip, make_scene

    return clip(make_scene(scenes, seed=seed), 0, min(length, scenes.num_frames)).frames
