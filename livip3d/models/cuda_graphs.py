"""The decoder replayed as CUDA graphs in inference (docs/design.md §12.4; latency targets: §14).

Six decoder layers launch about a thousand small kernels per frame; eagerly, the host's launch
overhead, not the GPU, sets the decoder's time. A CUDA graph launches them all at once. The
decoder has no host sync (a test checks it), so it can be captured as it is.
"""
from __future__ import annotations

from collections import OrderedDict, defaultdict
from typing import Any

import torch
from torch import nn

__all__ = ["DecoderGraphs"]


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
    """The same structure with every tensor replaced by an empty one of the same strides."""
    if isinstance(x, torch.Tensor):
        return torch.empty_strided(x.shape, x.stride(), dtype=x.dtype, device=x.device)
    if isinstance(x, (list, tuple)):
        return type(x)(_like(v) for v in x)
    if isinstance(x, dict):
        return {k: _like(v) for k, v in x.items()}
    return x


class _Graph:
    def __init__(self, decoder: nn.Module, args: tuple, pool) -> None:
        self.inputs = _like(args)
        for static, value in zip(_tensors(self.inputs), _tensors(args)):
            static.copy_(value)
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm-up on a side stream, as torch.cuda.graphs asks
            decoder(*self.inputs)
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph, pool=pool):
            self.outputs = decoder(*self.inputs)

    def __call__(self, args: tuple) -> dict:
        for static, value in zip(_tensors(self.inputs), _tensors(args)):
            static.copy_(value)
        self.graph.replay()
        return {k: v.clone() for k, v in self.outputs.items()}  # the next replay overwrites them


class DecoderGraphs:
    """Runs `decoder` as CUDA graphs where it can, else eagerly (same outputs).

    A call is replayed from a graph when the decoder is in eval mode, autograd is off, the inputs
    are on a CUDA device, every layer uses the "fused" backend (the reference ops copy Python
    numbers to the device, which a capture forbids) and no attention mask is given. A graph is
    captured per input signature (Nq, the sensor shapes and strides, dtypes, image_size, the
    autocast and TF32 settings, the parameters' addresses) on the signature's second call, so a track count seen once costs
    no capture; at most `max_graphs` are kept (least recently used dropped), sharing one memory
    pool. Each replay copies the inputs into the graph's own tensors (the sensors of a paper
    frame: about 250 MB, a fraction of a millisecond on an H100) and returns copies of its
    outputs.
    """

    def __init__(self, decoder: nn.Module, max_graphs: int = 4) -> None:
        if max_graphs < 1:
            raise ValueError(f"max_graphs must be >= 1, got {max_graphs}")
        self.decoder, self.max_graphs = decoder, max_graphs
        self.graphs: OrderedDict[Any, _Graph] = OrderedDict()
        self.calls: defaultdict[Any, int] = defaultdict(int)
        self.pool = None

    def eligible(self, query: torch.Tensor, attn_mask) -> bool:
        return (query.is_cuda and attn_mask is None and not self.decoder.training and not torch.is_grad_enabled()
                and all(layer.cross_attn.ops.fused for layer in self.decoder.layers))

    def __call__(self, query, query_pos, reference_points, sensors: dict, attn_mask=None) -> dict:
        if not self.eligible(query, attn_mask):
            return self.decoder(query, query_pos, reference_points, sensors, attn_mask)
        args = (query, query_pos, reference_points, sensors)
        # the parameters' addresses too: a graph reads them in place, so one captured before
        # `model.to(...)` or a parameter swap must not be replayed
        key = (_signature(args), torch.is_autocast_enabled("cuda"), torch.get_autocast_dtype("cuda"),
               torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32, torch.cuda.current_device(),
               tuple(t.data_ptr() for t in self.decoder.parameters()), tuple(t.data_ptr() for t in self.decoder.buffers()))
        graph = self.graphs.get(key)
        if graph is None:
            self.calls[key] += 1
            if self.calls[key] < 2:
                return self.decoder(*args)
            if self.pool is None:
                self.pool = torch.cuda.graph_pool_handle()
            graph = self.graphs[key] = _Graph(self.decoder, args, self.pool)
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
