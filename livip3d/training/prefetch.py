"""Synthetic scenes generated ahead of the training loop in a background thread.

Scene generation is numpy work (about a second per tiny scene on a small CPU); a thread makes
the next scenes while the model trains on the current one. The scenes depend only on their
seeds, so prefetching never changes what is trained on.
"""
from __future__ import annotations

import queue
import threading
from typing import Callable, Iterable, Iterator, TypeVar

__all__ = ["prefetched"]

T = TypeVar("T")
_DONE = object()


def prefetched(make: Callable[[int], T], keys: Iterable[int], depth: int = 2) -> Iterator[T]:
    """``make(key)`` for every key in order, computed up to `depth` keys ahead in a daemon thread
    (``depth <= 0``: computed in the caller's thread). An exception in `make` is re-raised in the
    consumer at the item where it happened."""
    keys = list(keys)
    if depth <= 0:
        for key in keys:
            yield make(key)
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
