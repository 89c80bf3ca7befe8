"""The decoder, or the decoder with the tracking and prediction after it, replayed as CUDA graphs
in inference (docs/design.md §12.4; latency targets: §14).

Six decoder layers launch about a thousand small kernels per frame, the memory attention, the
prediction heads and the tracker's update a few hundred more; eagerly, the host's launch
overhead, not the GPU, sets their time. A CUDA graph launches them all at once. None of them
syncs with the host (tests check it; the tracker only with a fixed track capacity and the score
rule for births), so they can be captured as they are.
"""
from __future__ import annotations

import dataclasses
import itertools
from collections import OrderedDict, defaultdict
from typing import Any, Sequence

import torch
from torch import nn

from .tracking import TrackState

__all__ = ["DecoderGraphs", "EncoderGraphs", "GraphCache", "HeadGraphs"]


def _signature(x: Any) -> Any:
    """What a captured graph depends on besides the values: shapes, strides, dtypes, devices, and
    the Python numbers (image_size as a tuple)."""
    if isinstance(x, torch.Tensor):
        return ("tensor", tuple(x.shape), x.stride(), x.dtype, x.device)
    if isinstance(x, (list, tuple)):
        return (type(x).__name__, tuple(_signature(v) for v in x))
    if isinstance(x, dict):
        return tuple((k, _signature(v)) for k, v in sorted(x.items()))
    return x


def _tensors(x: Any) -> list[torch.Tensor]:
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, (list, tuple)):
        return [t for v in x for t in _tensors(v)]
    if isinstance(x, dict):
        return [t for _, v in sorted(x.items()) for t in _tensors(v)]
    return []


def _like(x: Any) -> Any:
    """The same structure with every tensor replaced by an empty one of the same strides (of the
    same shape, contiguous, for an expanded view: a copy into memory its elements share is an
    error)."""
    if isinstance(x, torch.Tensor):
        if any(stride == 0 and size > 1 for stride, size in zip(x.stride(), x.shape)):
            return torch.empty(x.shape, dtype=x.dtype, device=x.device)
        return torch.empty_strided(x.shape, x.stride(), dtype=x.dtype, device=x.device)
    if isinstance(x, (list, tuple)):
        return type(x)(_like(v) for v in x)
    if isinstance(x, dict):
        return {k: _like(v) for k, v in x.items()}
    return x


def _clone(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.clone()
    if isinstance(x, (list, tuple)):
        return type(x)(_clone(v) for v in x)
    if isinstance(x, dict):
        return {k: _clone(v) for k, v in x.items()}
    return x


class _Graph:
    def __init__(self, fn, args: tuple, pool) -> None:
        self.inputs = _like(args)
        for static, value in zip(_tensors(self.inputs), _tensors(args)):
            static.copy_(value)
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm-up on a side stream, as torch.cuda.graphs asks
            fn(*self.inputs)
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph, pool=pool):
            self.outputs = fn(*self.inputs)

    def __call__(self, args: tuple) -> Any:
        for static, value in zip(_tensors(self.inputs), _tensors(args)):
            static.copy_(value)
        self.graph.replay()
        return _clone(self.outputs)  # the next replay overwrites them


class GraphCache:
    """Runs ``fn(*args)`` (CUDA tensors, and Python values, in lists, tuples and dicts) replayed
    from CUDA graphs: one captured per input signature (shapes, strides, dtypes, devices, the
    Python values, the autocast, TF32 and inference-mode settings, the addresses of the parameters
    and buffers of `modules` (those `fn` runs: a graph reads them in place); `settings`, the
    Python values it bakes in) on the signature's second call, so a signature seen
    once costs no capture; at most `max_graphs` are kept (least recently used dropped), sharing
    one memory pool. Each replay copies the inputs into the graph's own tensors and returns copies
    of its outputs. The caller decides what may be captured: `fn` must not sync with the host."""

    def __init__(self, fn, modules: nn.Module | Sequence[nn.Module], max_graphs: int = 4) -> None:
        if isinstance(max_graphs, bool) or not isinstance(max_graphs, int) or max_graphs < 1:
            raise ValueError(f"max_graphs must be an int >= 1, got {max_graphs!r}")
        self.fn, self.max_graphs = fn, max_graphs
        self.modules = [modules] if isinstance(modules, nn.Module) else list(modules)
        self.graphs: OrderedDict[Any, _Graph] = OrderedDict()
        self.calls: defaultdict[Any, int] = defaultdict(int)
        self.pool = None

    def settings(self) -> tuple:
        """Python values a captured graph bakes in besides its inputs (part of the key)."""
        return ()

    def run(self, *args) -> Any:
        # the tensors are walked every call (~0.1 us each): `model.to(...)` replaces buffers
        key = (self.settings(), _signature(args), torch.is_autocast_enabled("cuda"), torch.get_autocast_dtype("cuda"),
               torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32, torch.cuda.current_device(),
               torch.is_inference_mode_enabled(),
               tuple(t.data_ptr() for m in self.modules for t in itertools.chain(m.parameters(), m.buffers())))
        graph = self.graphs.get(key)
        if graph is None:
            self.calls[key] += 1
            if self.calls[key] < 2:
                return self.fn(*args)
            if self.pool is None:
                self.pool = torch.cuda.graph_pool_handle()
            graph = self.graphs[key] = _Graph(self.fn, args, self.pool)
            del self.calls[key]
            while len(self.graphs) > self.max_graphs:
                self.graphs.popitem(last=False)
        self.graphs.move_to_end(key)
        return graph(args)

    def clear(self) -> None:
        """Drops every captured graph (their memory returns to the caching allocator)."""
        self.graphs.clear()
        self.calls.clear()
        self.pool = None


class DecoderGraphs(GraphCache):
    """Runs `decoder` as CUDA graphs where it can, else eagerly (same outputs).

    A call is replayed from a graph (`GraphCache`: one per input signature, e.g. per query count)
    when the decoder is in eval mode, autograd is off, the inputs are on a CUDA device and every
    layer uses the "fused" backend (the reference ops copy Python numbers to the device, which a
    capture forbids). The sensors of a paper frame copied into the graph's inputs are about
    250 MB, a fraction of a millisecond on an H100.
    """

    def __init__(self, decoder: nn.Module, max_graphs: int = 4) -> None:
        super().__init__(decoder, decoder, max_graphs)
        self.decoder = decoder

    def eligible(self, query: torch.Tensor) -> bool:
        return (query.is_cuda and not self.decoder.training and not torch.is_grad_enabled()
                and all(layer.cross_attn.ops.fused for layer in self.decoder.layers))

    def __call__(self, query, query_pos, reference_points, sensors: dict, attn_mask=None) -> dict:
        if not self.eligible(query):
            return self.decoder(query, query_pos, reference_points, sensors, attn_mask)
        return self.run(query, query_pos, reference_points, sensors, attn_mask)


class HeadGraphs(GraphCache):
    """Everything of a frame after the sensor encoders (the decoder, the memory attention, the
    prediction heads, the box decoding and the tracker's update) replayed as one CUDA graph per
    signature, where a frame qualifies (`eligible`): inference on CUDA with the fused backend, a
    fixed track capacity (the state's shapes never change) and births by the score rule alone
    (the birth suppression runs on the host). `model` is the `LiViP3D`; ``run(sensors, state,
    transform)`` gives ``(output dict, next TrackState)`` as `LiViP3D.decode_and_track` does."""

    def __init__(self, model: nn.Module, max_graphs: int = 4) -> None:
        def head(sensors: dict, state: dict, transform):
            out, after = model.decode_and_track(sensors, TrackState(**state), transform, decoder=model.decoder)
            return out, _fields(after)

        # what decode_and_track runs (the encoders' parameters are not read)
        super().__init__(head, [model.decoder, model.tracker, model.interaction, model.trajectory], max_graphs)
        self.model = model

    def settings(self) -> tuple:
        tracker, config = self.model.tracker, self.model.config
        return (tracker.birth_score, tracker.death_score, tracker.max_misses, config.frame_interval,
                self.model.pc_range, self.model.backend)

    def eligible(self, state: TrackState) -> bool:
        model = self.model
        device = state.track_ids.device
        return (device.type == "cuda" and state.valid is not None and not model.training
                and not torch.is_grad_enabled() and model.ops.fused and model.tracker.birth_nms_radius <= 0)

    def __call__(self, sensors: dict, state: TrackState, transform):
        out, after = self.run(sensors, _fields(state), transform)
        return out, TrackState(**after)


class EncoderGraphs:
    """The sensor encoders' fixed-shape parts replayed as CUDA graphs in inference: the image
    backbone + FPN (`LiViP3D.image_features`) and the BEV backbone + neck
    (`LiViP3D.bev_from_canvas`), each a `GraphCache` (a graph per input shape, captured on its
    second use), keyed also by the model's backbone precision and memory layout."""

    def __init__(self, model: nn.Module, max_graphs: int = 4) -> None:
        self.model = model
        self._images = _ModelGraphs(model, model.image_features, [model.image_encoder], max_graphs)
        self._bev = _ModelGraphs(model, model.bev_from_canvas, [model.bev_backbone, model.bev_neck], max_graphs)

    def eligible(self, x: torch.Tensor) -> bool:
        return x.is_cuda and not self.model.training and not torch.is_grad_enabled()

    def images(self, images: torch.Tensor, channels_last: bool):
        return self._images.run(images, channels_last)

    def bev(self, canvas: torch.Tensor) -> torch.Tensor:
        return self._bev.run(canvas)

    @property
    def graphs(self) -> list:
        return [*self._images.graphs.values(), *self._bev.graphs.values()]

    def clear(self) -> None:
        self._images.clear()
        self._bev.clear()


class _ModelGraphs(GraphCache):
    def __init__(self, model: nn.Module, fn, modules: Sequence[nn.Module], max_graphs: int) -> None:
        super().__init__(fn, modules, max_graphs)
        self.model = model

    def settings(self) -> tuple:
        return (self.model.config.backbone_precision, self.model.config.channels_last)


def _fields(state: TrackState) -> dict:
    """A TrackState's fields by name (its tensors themselves, not copies)."""
    return {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}
