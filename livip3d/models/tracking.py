"""Tracking by queries (ViP3D / MOTR, docs/design.md §12.5): learned detection queries plus the queries of the
active tracks, a per-track FIFO memory bank with temporal attention to each track's own history,
and the birth / death rules.

The state between frames is a `TrackState` (one sample; the model runs batch 1 per clip). It
holds as many rows as there are tracks, or, with a track capacity (`Tracker.empty_state`'s
``capacity``), a fixed number of slots with a validity mask: then every frame has the same shapes
and no step of the tracker needs the host, so a whole frame can be replayed from a CUDA graph.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch
from torch import nn

from .decoder import scale_axes

__all__ = ["TrackState", "TemporalMemoryAttention", "Tracker", "propagate_reference_points", "suppress_births"]


@dataclass
class TrackState:
    """The active tracks of one sample. T = number of tracks, M = memory length.

    Attributes:
        query, query_pos: (T, E) the query and positional embedding each track brings to the next frame.
        reference_points: (T, 3) in [0, 1] over the point-cloud range, already moved into the next
            frame (see `propagate_reference_points`).
        track_ids: (T,) int64, unique within a clip.
        misses: (T,) int64, consecutive frames with a score below the death threshold.
        memory: (T, M, E) past output embeddings, oldest first; memory_valid: (T, M) bool.
        gt_ids: (T,) int64, the ground-truth track id a track is assigned to in training (-1: none).
        next_id: the id the next new track gets: 0 for no tracks yet, then a 0-dim int64 tensor on
            the tracks' device (kept there: counting the births on the host would be a
            synchronization per frame).
        valid: None (every row is a track), or with a track capacity (T,) bool: the slots that
            hold a track. The tracks fill the first slots, in the order the variable-size state
            keeps them; the other slots are zeros (track id -1, no memory).
        dropped: with a track capacity, a 0-dim int64 tensor on the tracks' device: the births
            refused so far because every slot was taken (0 without a capacity). Never silent:
            `LiViP3D.forward` warns when a clip ends with a non-zero count.
    """

    query: torch.Tensor
    query_pos: torch.Tensor
    reference_points: torch.Tensor
    track_ids: torch.Tensor
    misses: torch.Tensor
    memory: torch.Tensor
    memory_valid: torch.Tensor
    gt_ids: torch.Tensor
    next_id: int | torch.Tensor = 0
    valid: torch.Tensor | None = None
    dropped: int | torch.Tensor = 0

    @staticmethod
    def empty(embed_dims: int, memory_length: int, device=None, dtype=torch.float32, capacity: int = 0) -> "TrackState":
        """No tracks: no rows, or with ``capacity`` > 0 that many empty slots."""
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 0:
            raise ValueError(f"capacity must be an int >= 0 (0: no fixed capacity), got {capacity!r}")
        k = capacity
        z = torch.zeros(k, embed_dims, device=device, dtype=dtype)
        ids = torch.full((k,), -1, dtype=torch.int64, device=device)
        state = TrackState(z, z.clone(), torch.zeros(k, 3, device=device, dtype=dtype), ids, torch.zeros_like(ids),
                           torch.zeros(k, memory_length, embed_dims, device=device, dtype=dtype),
                           torch.zeros(k, memory_length, dtype=torch.bool, device=device), ids.clone())
        if capacity:
            zero = torch.zeros((), dtype=torch.int64, device=device)
            state = replace(state, next_id=zero, valid=torch.zeros(k, dtype=torch.bool, device=device),
                            dropped=zero.clone())
        return state

    def __len__(self) -> int:
        """The rows: the tracks, or with a capacity the slots (valid or not)."""
        return int(self.track_ids.shape[0])

    @property
    def capacity(self) -> int:
        """The number of slots of a fixed-capacity state; 0 for a variable-size one."""
        return len(self) if self.valid is not None else 0

    def row_valid(self) -> torch.Tensor:
        """(T,) bool: the rows that are tracks (every row of a variable-size state)."""
        if self.valid is not None:
            return self.valid
        return torch.ones(len(self), dtype=torch.bool, device=self.track_ids.device)

    def map_rows(self, fn) -> "TrackState":
        """A copy with ``fn(tensor, fill)`` applied to every per-track field (fill: the value of an
        empty row, -1 for the ids, 0 else); next_id, valid and dropped are kept."""
        return replace(self, **{name: fn(getattr(self, name), -1 if name in ("track_ids", "gt_ids") else 0)
                                for name in ("query", "query_pos", "reference_points", "track_ids", "misses",
                                             "memory", "memory_valid", "gt_ids")})

    def select(self, keep: torch.Tensor) -> "TrackState":
        """The tracks where `keep` (T,) bool is True (or the given indices)."""
        if keep.dtype == torch.bool:
            keep = keep.nonzero().squeeze(1)  # one host sync, not one per field's boolean indexing
        return self.map_rows(lambda t, fill: t[keep])

    def with_capacity(self, capacity: int) -> "TrackState":
        """This state's tracks in the first of `capacity` fixed slots (to continue a clip with a
        track capacity); ValueError if they do not fit."""
        tracks = self.row_valid()
        count = int(tracks.sum())  # a host sync, once
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < max(count, 1):
            raise ValueError(f"capacity must be an int >= the {count} tracks (and >= 1), got {capacity!r}")
        if len(self) < capacity:  # room to compact into: append empty rows
            pad = capacity - len(self)
            self = self.map_rows(lambda t, fill: torch.cat([t, t.new_full((pad, *t.shape[1:]), fill)]))
            tracks = torch.cat([tracks, tracks.new_zeros(pad)])
        device = self.track_ids.device
        next_id = torch.as_tensor(self.next_id, dtype=torch.int64, device=device)
        dropped = torch.as_tensor(self.dropped, dtype=torch.int64, device=device)
        return replace(self.compact(tracks, capacity), next_id=next_id, dropped=dropped)

    def compact(self, keep: torch.Tensor, capacity: int) -> "TrackState":
        """The rows where `keep` (T,) bool is True in the first slots of a `capacity`-slot state,
        in their order (what `select` keeps, padded); the other slots zeroed. No host sync: a
        stable sort puts the kept rows first. At most `capacity` rows may be kept (the caller
        cuts them to size)."""
        order = torch.argsort((~keep).to(torch.int8), stable=True)[:capacity]
        valid = keep[order]

        def slots(t: torch.Tensor, fill) -> torch.Tensor:
            taken = t[order]
            return taken.masked_fill(~valid.view(-1, *([1] * (taken.dim() - 1))), fill)

        return replace(self.map_rows(slots), valid=valid)


def propagate_reference_points(reference_points: torch.Tensor, velocity: torch.Tensor, dt: float,
                               pose_from: torch.Tensor, pose_to: torch.Tensor,
                               pc_range: Sequence[float]) -> torch.Tensor:
    """Moves reference points into the next frame: constant velocity for `dt` seconds, then the
    ego motion from the LiDAR frame of `pose_from` to that of `pose_to`.

    Args:
        reference_points: (T, 3) in [0, 1] over pc_range; velocity: (T, 2) m/s in the old frame.
        pose_from, pose_to: (4, 4) LiDAR-to-global poses of the two frames.
    Returns: (T, 3) in [0, 1] (clamped), same dtype.
    """
    return move_reference_points(reference_points, velocity, dt, relative_transform(pose_from, pose_to), pc_range)


def relative_transform(pose_from: torch.Tensor, pose_to: torch.Tensor) -> torch.Tensor:
    """(4, 4) float64: the LiDAR frame of `pose_from` to that of `pose_to` (both LiDAR-to-global).
    inv_ex (no error check): no host sync."""
    return torch.linalg.inv_ex(pose_to.double()).inverse @ pose_from.double()


def move_reference_points(reference_points: torch.Tensor, velocity: torch.Tensor, dt: float,
                          transform: torch.Tensor, pc_range: Sequence[float]) -> torch.Tensor:
    """`propagate_reference_points` with the frame-to-frame `transform` (4, 4) of `relative_transform`."""
    # Python-number range: no host-to-device copy.
    low = [float(v) for v in pc_range[:3]]
    extent = [float(pc_range[i + 3]) - low[i] for i in range(3)]
    xyz = scale_axes(reference_points, extent, low)
    xyz = torch.cat([xyz[:, :2] + velocity * dt, xyz[:, 2:]], dim=-1)
    transform = transform.to(xyz.dtype)
    moved = xyz @ transform[:3, :3].T + transform[:3, 3]
    return torch.stack([(moved[:, i] - low[i]) / extent[i] for i in range(3)], dim=-1).clamp(0, 1)


def suppress_births(candidates: torch.Tensor, is_track: torch.Tensor, kept_tracks: torch.Tensor,
                    centers: torch.Tensor, scores: torch.Tensor, radius: float,
                    labels: torch.Tensor | None = None) -> torch.Tensor:
    """Birth-time duplicate suppression (a BEV centre-distance NMS over new tracks only).

    A candidate birth is dropped when its centre lies within `radius` m (≤) of a track that
    lives on after this frame or of a higher-scored candidate birth kept in the same frame.
    Candidates are visited by descending score (ties: lower query index first), so the result is
    deterministic. With `labels`, only queries of the same label suppress each other
    (class-aware); else any class does. Existing tracks are never removed here.

    Args:
        candidates: (Nq,) bool, queries that would become new tracks.
        is_track, kept_tracks: (Nq,) bool, queries that are existing tracks / that stay tracks.
        centers: (Nq, 2) BEV box centres (m) in this frame; scores: (Nq,); labels: (Nq,) or None.
        radius: metres; <= 0 keeps every candidate.
    Returns: (Nq,) bool, the candidates that are born.
    """
    if radius <= 0:
        return candidates
    # The few candidates and tracks are handled on the host (a handful per frame), from one copy:
    # candidate flag, surviving-track flag, centre x, y, score, label (all exact in float64).
    columns = [candidates, kept_tracks & is_track, *centers.detach().unbind(-1), scores.detach()]
    if labels is not None:
        columns.append(labels)
    host = torch.stack([c.double() for c in columns], dim=1).cpu().numpy()  # the one host sync
    cand = np.flatnonzero(host[:, 0])
    if cand.size == 0:
        return candidates
    cand = cand[np.argsort(-host[cand, 4], kind="stable")]
    xy, lab = host[:, 2:4], (host[:, 5] if labels is not None else None)
    anchors = list(np.flatnonzero(host[:, 1]))
    born = np.zeros(host.shape[0], dtype=bool)
    for index in cand:
        if anchors:
            near = np.sqrt(((xy[anchors] - xy[index]) ** 2).sum(-1)) <= radius
            if lab is not None:
                near &= lab[anchors] == lab[index]
            if near.any():
                continue
        born[index] = True
        anchors.append(index)
    return from_host(torch.from_numpy(born), candidates.device)


def from_host(tensor: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A host tensor on `device`; to a GPU from pinned memory without blocking, so that the host
    does not wait for the copy (the caching host allocator keeps the pinned buffer until it is done)."""
    if device.type == "cuda":
        return tensor.pin_memory().to(device, non_blocking=True)
    return tensor.to(device)


class TemporalMemoryAttention(nn.Module):
    """Each query attends to its own past embeddings only (never to other tracks):
    MHA (Hh heads) with the query as the single target and its M memory slots as keys/values ->
    residual + LN -> FFN -> residual + LN. Queries with an empty memory pass through unchanged.
    No host synchronization: every query is computed, and those without a memory keep their input.

    Forward: embedding (T, E), memory (T, M, E), memory_valid (T, M) bool. Returns (T, E).
    """

    def __init__(self, embed_dims: int, num_heads: int = 8, ffn_dims: int = 512, dropout: float = 0.1) -> None:
        super().__init__()
        self.attention = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(embed_dims)
        self.ffn = nn.Sequential(nn.Linear(embed_dims, ffn_dims), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(ffn_dims, embed_dims))
        self.norm2 = nn.LayerNorm(embed_dims)

    def forward(self, embedding: torch.Tensor, memory: torch.Tensor, memory_valid: torch.Tensor) -> torch.Tensor:
        if embedding.shape[0] == 0:
            return embedding
        # Every query attends (no host sync to pick the ones with a memory): one without any valid
        # slot gets its slot 0 unmasked, so that its softmax stays finite (and its gradient too),
        # and keeps its embedding. Invalid slots are zeroed: a masked key gets no weight, but a
        # NaN in its value would still reach the output through 0 * NaN.
        # The rows of the queries without a memory enter as zeros too: their result is dropped, but
        # a NaN in them would reach every weight's gradient (LayerNorm's backward takes 0 * NaN).
        has_memory = memory_valid.any(dim=1)
        invalid = ~memory_valid
        memory = memory.masked_fill(invalid[:, :, None], 0)
        padding = torch.cat([invalid[:, :1] & has_memory[:, None], invalid[:, 1:]], dim=1)
        target = embedding.masked_fill(~has_memory[:, None], 0)[:, None]  # (T, 1, E): batch = query
        attended = self.attention(target, memory, memory, key_padding_mask=padding, need_weights=False)[0]
        x = self.norm1(target + attended)
        x = self.norm2(x + self.ffn(x)).squeeze(1)
        return torch.where(has_memory[:, None], x, embedding)


class Tracker(nn.Module):
    """Learned queries, the track memory and the track life cycle.

    Args:
        embed_dims: E; num_queries: learned detection queries (paper 300).
        memory_length: FIFO length of the memory bank (4).
        birth_score: a learned query becomes a track at score >= 0.4 (inference).
        death_score, max_misses: a track with score < 0.35 for 5 consecutive frames is dropped.
        birth_nms_radius: inference only: a learned query is not born as a new track within this
            BEV distance (m) of a track that lives on or of a higher-scored birth of the same frame
            (`suppress_births`; 0: off, the score rule alone). birth_nms_class_aware: only tracks
            of the same label suppress a birth.

    In training the life cycle follows the ground truth instead (MOTR): a learned query matched to
    a ground-truth agent becomes a track assigned to it, a track keeps its assignment while its
    agent is annotated and is dropped when it is not. Learned queries the caller marks as false
    tracks (``false_tracks``: unmatched ones scoring above the birth threshold, which inference
    would turn into tracks) become tracks without an assignment for one frame, so that track
    queries learn to score low when they follow nothing (MOTR's false-positive track
    augmentation); without it every track seen in training is a true one, and at inference a
    false track born from one confident query stays confident.
    """

    def __init__(self, embed_dims: int = 256, num_queries: int = 300, memory_length: int = 4, num_heads: int = 8,
                 ffn_dims: int = 512, dropout: float = 0.1, birth_score: float = 0.4, death_score: float = 0.35,
                 max_misses: int = 5, birth_nms_radius: float = 0.0, birth_nms_class_aware: bool = False) -> None:
        super().__init__()
        self.embed_dims, self.num_queries, self.memory_length = embed_dims, num_queries, memory_length
        self.birth_score, self.death_score, self.max_misses = birth_score, death_score, max_misses
        self.birth_nms_radius, self.birth_nms_class_aware = birth_nms_radius, birth_nms_class_aware
        self.query_embedding = nn.Embedding(num_queries, 2 * embed_dims)
        self.reference_points = nn.Linear(embed_dims, 3)
        self.memory_attention = TemporalMemoryAttention(embed_dims, num_heads, ffn_dims, dropout)
        # MOTR's query update: the output embedding becomes the next frame's query
        self.query_update = nn.Sequential(nn.Linear(embed_dims, ffn_dims), nn.ReLU(inplace=True),
                                          nn.Linear(ffn_dims, embed_dims))
        self.query_norm = nn.LayerNorm(embed_dims)

    def empty_state(self, device=None, dtype=torch.float32, capacity: int = 0) -> TrackState:
        """A `TrackState` without tracks (the start of a clip); ``capacity`` > 0: with that many
        fixed slots (see `TrackState`)."""
        return TrackState.empty(self.embed_dims, self.memory_length, device, dtype, capacity)

    def query_valid(self, state: TrackState) -> torch.Tensor:
        """(Nq,) bool over the decoder queries of `queries`: False for the empty slots of a
        fixed-capacity state (they must not be attended to), True for tracks and learned queries."""
        learned = torch.ones(self.num_queries, dtype=torch.bool, device=state.track_ids.device)
        return torch.cat([state.row_valid(), learned])

    def queries(self, state: TrackState) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The decoder input: tracks first, then the learned queries.

        Returns query, query_pos (Nq, 1, E) and reference_points (1, Nq, 3), Nq = T + num_queries."""
        pos, feature = self.query_embedding.weight.split(self.embed_dims, dim=1)
        reference = torch.sigmoid(self.reference_points(pos))
        query = torch.cat([state.query.to(feature.dtype), feature])
        query_pos = torch.cat([state.query_pos.to(pos.dtype), pos])
        reference = torch.cat([state.reference_points.to(reference.dtype), reference])
        return query[:, None], query_pos[:, None], reference[None]

    def memory_of_queries(self, state: TrackState, num_query: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(Nq, M, E) memory and (Nq, M) validity of all decoder queries (learned ones: empty)."""
        extra = num_query - len(state)
        memory = torch.cat([state.memory, state.memory.new_zeros(extra, *state.memory.shape[1:])])
        valid = torch.cat([state.memory_valid, state.memory_valid.new_zeros(extra, self.memory_length)])
        return memory, valid

    def update(self, state: TrackState, embedding: torch.Tensor, query_pos: torch.Tensor,
               next_reference_points: torch.Tensor, scores: torch.Tensor,
               assigned_gt_ids: torch.Tensor | None = None,
               false_tracks: torch.Tensor | None = None, centers: torch.Tensor | None = None,
               labels: torch.Tensor | None = None) -> tuple[TrackState, torch.Tensor]:
        """The tracks after one frame, and each query's track id.

        Args:
            state: the tracks that entered the frame (their queries are the first T decoder queries).
            embedding: (Nq, E) output embeddings (after the memory attention).
            query_pos: (Nq, E) the queries' positional embeddings.
            next_reference_points: (Nq, 3) the refined reference points moved into the next frame.
            scores: (Nq,) detection confidences.
            assigned_gt_ids: training only, (Nq,) the ground-truth track id each query is matched to
                in this frame (-1: none). None: inference rules (score thresholds).
            false_tracks: training only, optional (Nq,) bool: learned queries kept as tracks for
                the next frame without an assignment (their ground-truth id stays -1).
            centers, labels: inference only, (Nq, 2) BEV box centres (m) and (Nq,) labels of this
                frame, for the birth-time duplicate suppression (needed when birth_nms_radius > 0).
        Returns:
            the next `TrackState`, and (Nq,) int64 track ids (-1 for queries that are not tracks).

        A fixed-capacity state (``state.valid`` set) gives one of the same capacity: its empty
        slots take no part, and when more births qualify than there are free slots, those with
        the highest scores are born (ties: lower query index) and the others counted in
        ``dropped`` (and get track id -1). Otherwise it gives the same tracks as a variable-size
        state, in the same order, in its first slots.
        """
        num_tracks, num_query = len(state), embedding.shape[0]
        is_track = torch.arange(num_query, device=embedding.device) < num_tracks
        capacity = state.capacity
        # the empty slots of a fixed capacity are no tracks: never kept, never a birth's anchor
        slot_valid = self.query_valid(state)
        misses = torch.cat([state.misses, state.misses.new_zeros(num_query - num_tracks)])
        if assigned_gt_ids is None:
            low = scores < self.death_score
            misses = torch.where(low, misses + 1, torch.zeros_like(misses))
            keep = torch.where(is_track, misses < self.max_misses, scores >= self.birth_score) & slot_valid
            if self.birth_nms_radius > 0:
                if centers is None:
                    raise ValueError("birth_nms_radius > 0 needs the queries' centers")
                births = suppress_births(keep & ~is_track, is_track, keep, centers, scores, self.birth_nms_radius,
                                         labels if self.birth_nms_class_aware else None)
                keep = (keep & is_track) | births
            gt_ids = torch.full((num_query,), -1, dtype=torch.int64, device=embedding.device)
        else:
            keep = (assigned_gt_ids >= 0) & slot_valid
            if false_tracks is not None:
                keep = keep | (false_tracks & ~is_track)
            misses = torch.zeros_like(misses)
            gt_ids = assigned_gt_ids
        dropped = state.dropped
        if capacity:
            keep, refused = self._births_that_fit(keep, is_track, scores, capacity)
            dropped = dropped + refused
        ids = torch.full((num_query,), -1, dtype=torch.int64, device=embedding.device)
        ids[:num_tracks] = state.track_ids
        born = keep & ~is_track
        ids = torch.where(born, state.next_id + born.cumsum(0) - 1, ids)  # in query order, as an index_put
        ids = torch.where(keep, ids, torch.full_like(ids, -1))
        memory, valid = self.memory_of_queries(state, num_query)
        memory = torch.cat([memory[:, 1:], embedding[:, None]], dim=1)
        valid = torch.cat([valid[:, 1:], valid.new_ones(num_query, 1)], dim=1)
        next_query = self.query_norm(embedding + self.query_update(embedding))
        full = TrackState(next_query, query_pos, next_reference_points, ids, misses, memory, valid, gt_ids,
                          state.next_id + born.sum(), dropped=dropped)  # on the device: no sync
        return (full.compact(keep, capacity) if capacity else full.select(keep)), ids

    @staticmethod
    def _births_that_fit(keep: torch.Tensor, is_track: torch.Tensor, scores: torch.Tensor,
                         capacity: int) -> tuple[torch.Tensor, torch.Tensor]:
        """`keep` with the births beyond the free slots removed (the lowest-scored ones; ties: the
        higher query index), and how many were removed (0-dim). No host sync."""
        births = keep & ~is_track
        free = capacity - (keep & is_track).sum()
        ranked = torch.where(births, scores, torch.full_like(scores, -float("inf")))
        order = torch.argsort(ranked, descending=True, stable=True)
        rank = torch.empty_like(order).scatter_(0, order, torch.arange(order.shape[0], device=order.device))
        fits = births & (rank < free)
        return (keep & is_track) | fits, (births & ~fits).sum()
