"""Synthetic scenes generated ahead of the training loop, in a background thread or process.

Scene generation is numpy and Python work (about 0.1 s per tiny scene on this CPU). A thread
makes the next scenes while the model trains on the current one, but it shares the GIL with the
training loop: the tiny model's step is mostly short torch calls dispatched from Python, and a
thread generating scenes without pause slowed a 2-frame tiny step from 0.18 s to 0.43 s on this
2-core machine (a process beside it: 0.18 s). ``process=True`` generates in one worker process
instead (forked where the platform can, like torch's DataLoader workers; one torch thread);
`make` must then be picklable (a module-level function or
a `functools.partial` of one). The scenes depend only on their keys (seeds), so neither the
thread nor the process ever changes what is trained on.
"""
from __future__ import annotations

import multiprocessing
import queue
import threading
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable, Iterator, TypeVar

__all__ = ["prefetched", "first_frames"]

T = TypeVar("T")
_DONE = object()


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


def prefetched(make: Callable[[int], T], keys: Iterable[int], depth: int = 2, process: bool = False) -> Iterator[T]:
    """``make(key)`` for every key in order, computed up to `depth` keys ahead in a daemon thread,
    or in a worker process with ``process=True`` (``depth <= 0``: computed in the caller's
    thread). An exception in `make` is re-raised in the consumer at the item where it happened."""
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


def _in_process(make: Callable[[int], T], keys: list, depth: int) -> Iterator[T]:
    """`prefetched` in one worker process: `depth` keys submitted ahead, results in order."""
    if not keys:
        return
    # fork where there is one, as torch's DataLoader workers do on Linux (the worker runs numpy
    # and builds tensors, with one torch thread); spawn elsewhere (then `make`'s module is imported)
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    executor = ProcessPoolExecutor(max_workers=1, mp_context=context, initializer=_one_thread)
    pending: deque = deque()
    upcoming = iter(keys)
    try:
        for key in upcoming:
            pending.append(executor.submit(make, key))
            if len(pending) >= depth:
                break
        while pending:
            value = pending.popleft().result()  # re-raises the worker's exception here
            for key in upcoming:
                pending.append(executor.submit(make, key))
                break
            yield value
    finally:
        for future in pending:
            future.cancel()
        executor.shutdown(wait=True, cancel_futures=True)


def first_frames(scenes, length: int, seed: int) -> list:
    """The first `length` key frames (at most the scene's) of the synthetic scene of `seed` under
    scene config `scenes`: a training clip, as a picklable callable for ``process=True``
    (``functools.partial(first_frames, scenes, length)``)."""
    from ..data.scenes import clip, make_scene

    return clip(make_scene(scenes, seed=seed), 0, min(length, scenes.num_frames)).frames
