"""Li-ViP3D++: end-to-end camera + LiDAR detection, tracking and trajectory prediction (docs/design.md §12).

Per frame of a clip: LiDAR points -> `PillarEncoder` -> `BEVBackbone` + `BEVNeck` -> BEV map
(1, E, H, W); 6 images -> `ImageEncoder` -> L levels (1, 6, E, H_l, W_l); track queries + learned
queries -> `Decoder` (QGDF cross-attention) -> memory attention over each track's own history ->
map-free interaction -> K trajectories; the tracks are carried to the next frame (`Tracker`).
One sample at a time (batch 1): the number of tracks differs per sample.
"""
from __future__ import annotations

import contextlib
import sys
import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Sequence

import torch
from torch import nn

from .backbones import BEVBackbone, BEVNeck, ImageEncoder
from .backend import OpSet
from .cuda_graphs import DecoderGraphs, EncoderGraphs, HeadGraphs
from .decoder import Decoder, decode_boxes
from .losses import assign_queries
from .pillar_encoder import PillarEncoder
from .prediction import MapFreeInteraction, TrajectoryDecoder
from .qgdf import QGDF, GateSchedule
from .tracking import Tracker, move_reference_points, relative_transform

__all__ = ["ModelConfig", "LiViP3D", "build_model", "detections", "mean_lidar_weight", "TINY", "PAPER"]


@dataclass(frozen=True)
class ModelConfig:
    """Every size of the model. Lengths in metres, angles in radians.

    The BEV neck's output width (sum of ``neck_channels``) and the FPN width must equal
    ``embed_dims``: both are sampled by QGDF as E-channel maps. ``image_size_mode`` is the size
    projected pixels are normalized by (docs/design.md §2): "unpadded" (the image, as DETR3D and the public
    code do) or "padded" (the padded input the features come from). ``channels_last``: on CUDA,
    the image and BEV backbones run on ``torch.channels_last`` (NHWC) maps, the layout cuDNN's
    tensor-core convolutions and the fused sampling ops read fastest; the outputs are the same
    values (ignored on the CPU, where the fused ops read contiguous maps). ``track_capacity``:
    0, or in inference a fixed number of track slots (docs/design.md §12.5): every frame then
    has Nq = track_capacity + num_queries queries and the same shapes, the empty slots masked
    out, so that the whole frame can be replayed from CUDA graphs (`LiViP3D.use_cuda_graphs`).
    ``backbone_precision``: "float32", or "bfloat16": on CUDA the image backbone + FPN and the
    BEV backbone + neck run under bf16 autocast, their outputs cast back to float32, and the
    decoder and heads stay in float32 (ignored on the CPU; full-model autocast also casts
    around the fused ops of the decoder).
    """

    embed_dims: int = 256
    num_heads: int = 8
    num_layers: int = 6
    num_queries: int = 300
    ffn_dims: int = 512
    dropout: float = 0.1
    num_classes: int = 7
    num_cameras: int = 6
    num_levels: int = 4
    point_cloud_range: tuple[float, ...] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    voxel_size: tuple[float, float, float] = (0.2, 0.2, 8.0)
    max_points: int = 32
    max_voxels: int = 20000
    point_channels: int = 5
    pillar_channels: int = 64
    bev_channels: tuple[int, ...] = (64, 128, 256)
    bev_blocks: tuple[int, ...] = (2, 4, 4)
    bev_strides: tuple[int, ...] = (2, 2, 2)
    neck_channels: tuple[int, ...] = (64, 96, 96)
    neck_strides: tuple[int, ...] = (1, 2, 4)
    image_backbone: str = "resnet50"
    image_backbone_kwargs: dict = field(default_factory=dict)
    pad_divisor: int = 32
    image_size_mode: str = "unpadded"
    num_points: int = 4
    offset_scale: float = 1.5
    camera_weight_mode: str = "softmax"
    use_gating: bool = True
    use_offsets: bool = True
    gate_switch_step: int = 28000
    memory_length: int = 4
    birth_score: float = 0.4
    death_score: float = 0.35
    max_misses: int = 5
    birth_nms_radius: float = 0.0
    birth_nms_class_aware: bool = False
    num_modes: int = 6
    num_steps: int = 12
    frame_interval: float = 0.5
    channels_last: bool = True
    track_capacity: int = 0
    backbone_precision: str = "float32"


PAPER = ModelConfig()
TINY = ModelConfig(embed_dims=64, num_layers=2, num_queries=100, ffn_dims=128, dropout=0.0, voxel_size=(0.8, 0.8, 8.0),
                   max_voxels=8000, pillar_channels=16, bev_channels=(16, 32, 64), bev_blocks=(1, 1, 1),
                   neck_channels=(16, 24, 24), image_backbone="small",
                   image_backbone_kwargs=dict(widths=(16, 32, 64), stem=8), gate_switch_step=2000,
                   birth_score=0.3, death_score=0.25, birth_nms_radius=3.0, birth_nms_class_aware=True)


class LiViP3D(nn.Module):
    """The Li-ViP3D++ model (see the module docstring).

    Args:
        config: a `ModelConfig`.
        backend: "fused" (livip3d.ops) or "reference" (pure-torch references) for every op;
            change it later with `set_backend`. The model holds one `OpSet` (``self.ops``), the
            object every module that calls an op was given.

    ``forward(frames, use_ground_truth=None, modalities=("camera", "lidar"))`` runs a clip (a
    `livip3d.data.Clip` or a list of `Frame`) and returns one dict per frame; Nq = active tracks
    entering the frame + learned queries, K modes, T steps:

    * boxes (Nq, 9) x, y, z, w, l, h, yaw, vx, vy (m, rad, m/s; the frame's LiDAR frame),
      labels (Nq,), scores (Nq,) sigmoid confidence of the label,
    * track_ids (Nq,) int64, -1 for queries that are not (or no longer) tracks after this frame,
    * trajectories (Nq, K, T, 2) absolute xy m (relative_trajectories: the same minus the box
      centre), trajectory_probs (Nq, K), mode_logits (Nq, K),
    * gates (layers, Nq, 2) modality weights (camera, LiDAR) of every decoder layer,
    * cls_logits (layers, Nq, C), box_code (layers, Nq, 10): per-layer head outputs for the loss,
    * gt_index (Nq,) when ground truth is used: the row of the matched agent in ``frame.boxes``,
    * query_valid (Nq,) bool: False for the empty track slots of a fixed track capacity (their
      rows hold no detection; `detections` leaves them out), True everywhere without one.

    With ``config.track_capacity`` > 0 and no ground truth (inference), the tracks live in that
    many fixed slots (`TrackState`): the first ``track_capacity`` rows of every output are the
    slots, the tracks first, then ``num_queries`` rows of learned queries. The valid rows hold
    the same values as without a capacity (to rounding) unless a frame has more births than free
    slots: then the highest-scored are born, and the clip warns with the count refused.

    ``state``: a `TrackState` to continue from (default: no tracks); the state after the last
    frame is kept in ``self.last_state``, so a long sequence can be run clip by clip.

    With ``use_ground_truth`` (default: ``self.training``) the tracks follow the ground-truth
    assignment (training); else the score thresholds decide. ``modalities`` may drop "camera" or
    "lidar" (that branch's feature is zero: the paper's single-modality ablations). Degraded
    input: a frame's missing cameras are marked by ``frame.camera_valid`` (never read, see
    `sensors`), and a camera whose image holds NaN / inf counts as missing; an empty point cloud
    gives an all-zero pillar canvas; images that are None or not floating (uint8: divide by 255)
    raise a TypeError naming ``images``; a wrong image count, a mis-shaped
    calibration or points with too few channels raise a ValueError naming the field.
    """

    def __init__(self, config: ModelConfig = PAPER, backend: str = "fused") -> None:
        super().__init__()
        c = config
        if isinstance(c.track_capacity, bool) or not isinstance(c.track_capacity, int) or c.track_capacity < 0:
            raise ValueError(f"track_capacity must be an int >= 0 (0: as many tracks as there are), got "
                             f"{c.track_capacity!r}")
        if c.backbone_precision not in ("float32", "bfloat16"):
            raise ValueError(f"backbone_precision must be 'float32' or 'bfloat16', got {c.backbone_precision!r}")
        if c.image_size_mode not in ("unpadded", "padded"):
            raise ValueError(f"image_size_mode must be 'unpadded' or 'padded', got {c.image_size_mode!r}")
        if sum(c.neck_channels) != c.embed_dims:
            raise ValueError(f"the BEV neck gives {sum(c.neck_channels)} channels but embed_dims = {c.embed_dims}")
        self.config = c
        self.ops = OpSet(backend)  # shared by the pillar encoder and every QGDF
        self.pc_range = tuple(float(v) for v in c.point_cloud_range)
        self.pillars = PillarEncoder(c.point_channels, c.pillar_channels, c.voxel_size, c.point_cloud_range,
                                     c.max_points, c.max_voxels, self.ops)
        self.bev_backbone = BEVBackbone(c.pillar_channels, c.bev_channels, c.bev_blocks, c.bev_strides)
        self.bev_neck = BEVNeck(c.bev_channels, c.neck_channels, c.neck_strides)
        self.image_encoder = ImageEncoder(c.image_backbone, c.embed_dims, c.num_levels, c.pad_divisor,
                                          **c.image_backbone_kwargs)
        self.gate_schedule = GateSchedule(switch_step=c.gate_switch_step)
        qgdf = QGDF(c.embed_dims, c.num_cameras, c.num_levels, c.point_cloud_range, c.num_heads, c.num_points,
                    c.offset_scale, camera_weight_mode=c.camera_weight_mode, use_gating=c.use_gating,
                    use_offsets=c.use_offsets, dropout=c.dropout, gate_schedule=self.gate_schedule, backend=self.ops)
        self.decoder = Decoder(qgdf, c.num_layers, c.num_heads, c.ffn_dims, c.dropout, c.num_classes)
        self.decoder_graphs: DecoderGraphs | None = None  # see use_cuda_graphs
        self.head_graphs: HeadGraphs | None = None
        self.encoder_graphs: EncoderGraphs | None = None
        self.tracker = Tracker(c.embed_dims, c.num_queries, c.memory_length, c.num_heads, c.ffn_dims, c.dropout,
                               c.birth_score, c.death_score, c.max_misses, c.birth_nms_radius,
                               c.birth_nms_class_aware)
        self.interaction = MapFreeInteraction(c.embed_dims, c.num_heads, c.ffn_dims, c.dropout, c.memory_length)
        self.trajectory = TrajectoryDecoder(c.embed_dims, c.num_modes, c.num_steps)

    @property
    def backend(self) -> str:
        """The backend every op of the model runs on: "fused" or "reference"."""
        return self.ops.name

    def set_backend(self, backend: str) -> None:
        """Switches every op of the model to "fused" or "reference" (the shared `OpSet`)."""
        self.ops.select(backend)

    def use_cuda_graphs(self, enabled: bool = True, max_graphs: int = 4, scope: str = "decoder") -> None:
        """Replays the decoder from CUDA graphs in inference on CUDA (eval, no grad, fused
        backend), where eagerly the host's kernel launches set its time; same outputs. See
        `livip3d.models.cuda_graphs.DecoderGraphs` (a graph per query count, captured on its second
        use, at most `max_graphs` kept). ``scope="decoder_and_tracking"``: with a fixed track
        capacity (``ModelConfig.track_capacity``) and births by the score rule alone
        (``birth_nms_radius`` 0), everything after the sensor encoders, the decoder, memory
        attention, prediction, box decoding and the tracker's update, as one graph
        (`livip3d.models.cuda_graphs.HeadGraphs`); frames that do not qualify replay the decoder
        alone. ``scope="frame"``: also the image backbone + FPN and the BEV backbone + neck, each as
        a graph per input shape (`livip3d.models.cuda_graphs.EncoderGraphs`): of a frame, only the
        pillar encoding (its point count changes every frame), the missing-camera mask and the
        copies into the graphs' inputs run eagerly. ``enabled=False`` drops the graphs."""
        scopes = ("decoder", "decoder_and_tracking", "frame")
        if scope not in scopes:
            raise ValueError(f"scope must be one of {scopes}, got {scope!r}")
        for graphs in (self.decoder_graphs, self.head_graphs, self.encoder_graphs):
            if graphs is not None:
                graphs.clear()
        self.decoder_graphs = DecoderGraphs(self.decoder, max_graphs) if enabled else None
        self.head_graphs = HeadGraphs(self, max_graphs) if enabled and scope != "decoder" else None
        self.encoder_graphs = EncoderGraphs(self, max_graphs) if enabled and scope == "frame" else None

    def set_training_step(self, step: int) -> None:
        """Sets the step the modality gate's temperature / floor schedule reads (saved in state_dict)."""
        self.gate_schedule.set_step(step)

    # ------------------------------------------------------------------------------- sensors
    def encode_lidar(self, points: torch.Tensor) -> torch.Tensor:
        """(N, C) points (N may be 0) -> BEV map (1, E, H, W)."""
        if points.dim() != 2 or points.shape[1] != self.config.point_channels:
            raise ValueError(f"points must be (N, {self.config.point_channels}), got shape {tuple(points.shape)}")
        dtype = self.bev_neck.blocks[0][0].weight.dtype
        canvas = self.pillars(points.to(dtype))
        if self._channels_last(canvas):
            canvas = canvas.contiguous(memory_format=torch.channels_last)
        if self.encoder_graphs is not None and self.encoder_graphs.eligible(canvas):
            return self.encoder_graphs.bev(canvas)
        return self.bev_from_canvas(canvas)

    def bev_from_canvas(self, canvas: torch.Tensor) -> torch.Tensor:
        """The BEV backbone + neck: pillar canvas (1, C, H, W) -> BEV map (1, E, H', W'), under
        bf16 autocast with ``backbone_precision="bfloat16"`` on CUDA (the map cast back)."""
        bf16 = self._bf16_backbones(canvas)
        with self._bf16_autocast(canvas, bf16):
            bev = self.bev_neck(self.bev_backbone(canvas))
        return bev.to(canvas.dtype) if bf16 else bev

    def _bf16_backbones(self, x: torch.Tensor) -> bool:
        return self.config.backbone_precision == "bfloat16" and x.is_cuda

    @staticmethod
    def _bf16_autocast(x: torch.Tensor, enabled: bool):
        """bf16 autocast where enabled (without the cast cache: each weight is cast where it is
        used, once per call anyway, and no cached cast outlives a CUDA graph's capture); else
        nothing (``autocast(enabled=False)`` would switch off an autocast around the call)."""
        if not enabled:
            return contextlib.nullcontext()
        return torch.autocast(x.device.type, dtype=torch.bfloat16, cache_enabled=False)

    def _channels_last(self, x: torch.Tensor) -> bool:
        return self.config.channels_last and x.is_cuda

    def _check_images(self, images: torch.Tensor) -> None:
        if not isinstance(images, torch.Tensor):
            raise TypeError(f"images must be a float tensor ({self.config.num_cameras}, 3, H, W) in [0, 1], got "
                            f"{type(images).__name__}; for a frame without cameras keep zero images and set "
                            "Frame.camera_valid all False, or run with modalities=('lidar',)")
        if not images.dtype.is_floating_point:
            hint = " (divide 8-bit images by 255)" if images.dtype == torch.uint8 else ""
            raise TypeError(f"images must be a floating tensor in [0, 1], got {images.dtype}{hint}")
        if images.dim() != 4 or images.shape[0] != self.config.num_cameras or images.shape[1] != 3:
            raise ValueError(f"images must be ({self.config.num_cameras}, 3, H, W), got shape {tuple(images.shape)}; "
                             "for a missing camera keep its slot (any content) and set Frame.camera_valid")

    def encode_images(self, images: torch.Tensor) -> tuple[list[torch.Tensor], tuple[int, int]]:
        """(Ncam, 3, H, W) images in [0, 1] -> L levels (1, Ncam, E, H_l, W_l) and the padded (H, W)."""
        self._check_images(images)
        dtype = self.decoder.reg_branches[0][0].weight.dtype
        images = images[None].to(dtype)
        channels_last = self._channels_last(images)
        if self.encoder_graphs is not None and self.encoder_graphs.eligible(images):
            return self.encoder_graphs.images(images, channels_last)
        return self.image_features(images, channels_last)

    def image_features(self, images: torch.Tensor, channels_last: bool) -> tuple[list[torch.Tensor], tuple[int, int]]:
        """`ImageEncoder` on (1, Ncam, 3, H, W) images, under bf16 autocast with
        ``backbone_precision="bfloat16"`` on CUDA (the levels cast back to the images' dtype)."""
        bf16 = self._bf16_backbones(images)
        with self._bf16_autocast(images, bf16):
            levels, padded = self.image_encoder(images, channels_last=channels_last)
        return ([lvl.to(images.dtype) for lvl in levels] if bf16 else levels), padded

    def sensors(self, frame, modalities: Sequence[str]) -> dict:
        """The QGDF sensor inputs of one frame (None for a dropped modality).

        Missing cameras (``frame.camera_valid`` False) are the documented degraded mode: their
        images are replaced by zeros before the backbone (whatever the frame holds there, NaN
        included, is never read) and their projection by one that sees nothing (depth -1 for every
        point), so no query samples them and the camera weights are a softmax over the cameras
        that remain; with every camera missing the image branch contributes zeros. A camera marked
        valid whose image holds a NaN or an infinity is treated as missing too (a mask computed on
        the device, no host synchronization). ``frame.images`` must be a floating tensor in [0, 1]:
        None or an integer tensor (uint8: divide by 255) is a TypeError naming ``images``.
        """
        unknown = set(modalities) - {"camera", "lidar"}
        if unknown:
            raise ValueError(f"modalities must be drawn from ('camera', 'lidar'), got {tuple(modalities)}")
        out = dict(mlvl_feats=None, lidar2img=None, image_size=None, bev=None)
        if "camera" in modalities:
            if tuple(frame.lidar2img.shape) != (self.config.num_cameras, 4, 4):
                raise ValueError(f"lidar2img must be ({self.config.num_cameras}, 4, 4), got {tuple(frame.lidar2img.shape)}")
            images, lidar2img = self._present_cameras(frame)
            out["mlvl_feats"], padded = self.encode_images(images)
            out["lidar2img"] = lidar2img[None]
            unpadded = tuple(float(v) for v in frame.image_size.tolist())
            out["image_size"] = unpadded if self.config.image_size_mode == "unpadded" else tuple(map(float, padded))
        if "lidar" in modalities:
            out["bev"] = self.encode_lidar(frame.points)
        return out

    def _present_cameras(self, frame) -> tuple[torch.Tensor, torch.Tensor]:
        """The frame's images and lidar2img with its missing cameras blanked: those marked so by
        `camera_valid` and those whose image holds a NaN or an infinity (a broken camera stream is
        a missing camera, never NaN outputs). The non-finite test is a mask on the images' device,
        never read on the host: no synchronization."""
        images = frame.images
        self._check_images(images)  # before the mask is broadcast over it
        valid = getattr(frame, "camera_valid", None)
        cams = self.config.num_cameras
        if valid is not None and (not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool
                                  or tuple(valid.shape) != (cams,)):
            raise ValueError(f"camera_valid must be a ({cams},) bool tensor (False: the camera is missing), got "
                             f"{getattr(valid, 'dtype', type(valid).__name__)} of shape {tuple(getattr(valid, 'shape', ()))}")
        present = torch.isfinite(images).flatten(1).all(1)  # (Ncam,) on the images' device
        if valid is not None:
            present = present & valid.to(images.device)
        missing = ~present
        images = images.masked_fill(missing[:, None, None, None], 0.0)
        sees_nothing = torch.zeros(4, 4, dtype=frame.lidar2img.dtype, device=frame.lidar2img.device)
        sees_nothing[2, 3].fill_(-1.0)  # depth -1 < eps for every point: invalid in the projection mask
        lidar2img = torch.where(missing.to(frame.lidar2img.device)[:, None, None], sees_nothing, frame.lidar2img)
        return images, lidar2img

    # -------------------------------------------------------------------------------- frames
    def forward_frame(self, frame, state, next_pose: torch.Tensor | None, use_ground_truth: bool,
                      modalities: Sequence[str] = ("camera", "lidar")):
        """One frame: (output dict, see the class docstring; the next `TrackState`)."""
        sensors = self.sensors(frame, modalities)
        transform = None if next_pose is None else relative_transform(frame.ego_pose, next_pose)
        if not use_ground_truth and self.head_graphs is not None and self.head_graphs.eligible(state):
            return self.head_graphs(sensors, state, transform)
        return self.decode_and_track(sensors, state, transform, frame if use_ground_truth else None)

    def decode_and_track(self, sensors: dict, state, transform: torch.Tensor | None, truth=None,
                         decoder: nn.Module | None = None):
        """A frame after its sensor encoders: the decoder on the tracks and learned queries, the
        memory attention, prediction and the tracker's update. sensors: of `sensors`; state: the
        `TrackState` entering the frame; transform: (4, 4) from this frame's LiDAR frame to the
        next one's (`relative_transform`), None for a clip's last frame; truth: the `Frame` whose
        ground truth the tracks follow (training), None for the inference rules; decoder: the
        module to run the decoder with (default: its CUDA graphs if on, else the decoder).
        Returns (output dict, the next `TrackState`)."""
        use_ground_truth = truth is not None
        query, query_pos, reference = self.tracker.queries(state)
        query_valid = self.tracker.query_valid(state)
        # empty track slots are never attended to (a track capacity); None: every query is valid
        attn_mask = None if state.valid is None else (~query_valid)[None].expand(len(query_valid), -1).contiguous()
        if decoder is None:
            decoder = self.decoder if self.decoder_graphs is None else self.decoder_graphs
        decoded = decoder(query, query_pos, reference, sensors, attn_mask)
        hidden = decoded["hidden"][-1, 0]  # (Nq, E)
        memory, memory_valid = self.tracker.memory_of_queries(state, hidden.shape[0])
        # Only the tracks (the first len(state) queries, a size known on the host) can have a
        # memory; the learned queries pass through.
        tracks = len(state)
        embedding = torch.cat([self.tracker.memory_attention(hidden[:tracks], state.memory, state.memory_valid),
                               hidden[tracks:]]) if tracks else hidden
        agents = self.interaction(embedding, memory, memory_valid, None if state.valid is None else query_valid)
        relative, mode_logits = self.trajectory(agents)
        cls_logits, box_code = decoded["cls_logits"][:, 0], decoded["box_code"][:, 0]
        boxes = decode_boxes(box_code[-1], self.pc_range)
        scores, labels = torch.sigmoid(cls_logits[-1]).max(dim=-1)
        # trajectories hang on the detected centre; the centre is trained by the box loss only
        trajectories = relative + boxes[:, None, None, :2].detach()
        out = dict(boxes=boxes, labels=labels, scores=scores, trajectories=trajectories,
                   relative_trajectories=relative,
                   trajectory_probs=torch.softmax(mode_logits, dim=-1), mode_logits=mode_logits,
                   gates=decoded["gates"][:, 0], cls_logits=cls_logits, box_code=box_code, query_valid=query_valid)
        assigned = false_tracks = None
        if use_ground_truth:
            gt_index = assign_queries(cls_logits[-1], box_code[-1], state.gt_ids, truth.boxes, truth.labels,
                                      truth.track_ids, self.pc_range)
            out["gt_index"] = gt_index
            assigned = torch.where(gt_index >= 0, truth.track_ids[gt_index.clamp(min=0)] if len(truth.track_ids)
                                   else gt_index, torch.full_like(gt_index, -1))
            # unmatched learned queries that inference would make tracks: false tracks for a frame
            learned = torch.arange(gt_index.shape[0], device=gt_index.device) >= len(state)
            false_tracks = learned & (gt_index < 0) & (scores.detach() >= self.tracker.birth_score)
        next_reference = decoded["reference_points"][0]
        if transform is not None:
            next_reference = move_reference_points(next_reference, boxes[:, 7:9].detach(), self.config.frame_interval,
                                                   transform, self.pc_range)
        state, track_ids = self.tracker.update(state, embedding, query_pos[:, 0], next_reference, scores.detach(),
                                               assigned, false_tracks, centers=boxes[:, :2].detach(),
                                               labels=labels)
        out["track_ids"] = track_ids
        return out, state

    def forward(self, frames, use_ground_truth: bool | None = None,
                modalities: Sequence[str] = ("camera", "lidar"), state=None) -> list[dict]:
        frames = list(getattr(frames, "frames", frames))
        if not frames:
            raise ValueError("a clip needs at least one frame")
        use_ground_truth = self.training if use_ground_truth is None else use_ground_truth
        dtype = self.decoder.reg_branches[0][0].weight.dtype
        device = self.decoder.reg_branches[0][0].weight.device
        if state is None:  # a track capacity in inference only: training follows the ground truth
            capacity = 0 if use_ground_truth else self.config.track_capacity
            state = self.tracker.empty_state(device, dtype, capacity)
        if use_ground_truth and state.valid is not None:
            raise ValueError("a TrackState with a track capacity is for inference: training follows the ground truth "
                             "with a variable-size state (pass state=None or one without a capacity)")
        dropped_before = state.dropped
        outputs = []
        for index, frame in enumerate(frames):
            next_pose = frames[index + 1].ego_pose if index + 1 < len(frames) else None
            out, state = self.forward_frame(frame, state, next_pose, use_ground_truth, modalities)
            outputs.append(out)
        self.last_state = state
        if state.valid is not None:
            refused = int(state.dropped - dropped_before)  # one host sync per clip, not per frame
            if refused:
                warnings.warn(f"{refused} births in this clip found every one of the {state.capacity} track slots "
                              "taken and were not born (the lowest-scored of their frames); raise "
                              "ModelConfig.track_capacity", RuntimeWarning, stacklevel=_caller_stacklevel())
        return outputs


def _caller_stacklevel() -> int:
    """The `warnings.warn` stacklevel of the first frame outside this file and torch.nn's modules
    (the user's call of the model, through Module.__call__ and any hooks)."""
    frame, level = sys._getframe(1), 1
    while frame is not None and (frame.f_code.co_filename == __file__
                                 or "torch/nn/modules" in frame.f_code.co_filename.replace("\\", "/")):
        frame, level = frame.f_back, level + 1
    return level


def detections(output: dict, tracks_only: bool = True) -> dict:
    """One frame's output in the input format of `livip3d.metrics.end_to_end_metrics`:
    centers (N, 2) m, scores (N,), labels (N,), trajs (N, K, T, 2) m, traj_scores (N, K) as numpy,
    keeping the queries that are tracks after the frame (or all queries)."""
    keep = output["track_ids"] >= 0 if tracks_only else output.get(
        "query_valid", torch.ones_like(output["scores"], dtype=torch.bool))
    return dict(centers=output["boxes"][keep, :2].detach().cpu().numpy(),
                scores=output["scores"][keep].detach().cpu().numpy(),
                labels=output["labels"][keep].cpu().numpy(),
                trajs=output["trajectories"][keep].detach().cpu().numpy(),
                traj_scores=output["trajectory_probs"][keep].detach().cpu().numpy())


def mean_lidar_weight(outputs: Sequence[dict], tracks_only: bool = True) -> float:
    """The mean LiDAR weight of the modality gate (last decoder layer) over the queries of a
    clip's frame outputs that are tracks (or over all queries): the paper's modality-reliance
    figure (about 0.46 for the trained model). NaN when there is no such query."""
    weights = [o["gates"][-1, :, 1][o["track_ids"] >= 0 if tracks_only else o.get(
        "query_valid", torch.ones_like(o["track_ids"], dtype=torch.bool))] for o in outputs]
    flat = torch.cat(weights).detach() if weights else torch.zeros(0)
    return float(flat.mean()) if flat.numel() else float("nan")


def build_model(name: str = "tiny", backend: str = "fused", **overrides) -> LiViP3D:
    """A `LiViP3D` by name: "tiny" (CPU: E = 64, 2 layers, 100 queries, 0.8 m pillars, small CNN) or
    "paper" (docs/design.md §1: E = 256, 6 layers, 300 queries, 0.2 m pillars, ResNet-50 + FPN: torchvision's
    when installed, else the built-in copy). `overrides` replace `ModelConfig` fields."""
    configs = {"tiny": TINY, "paper": PAPER}
    if name not in configs:
        raise ValueError(f"model name must be one of {tuple(configs)}, got {name!r}")
    return LiViP3D(replace(configs[name], **overrides), backend=backend)
