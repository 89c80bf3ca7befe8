"""Li-ViP3D++ modules written on livip3d.ops."""
from .backbones import BEVBackbone, BEVNeck, FPN, ImageEncoder, ResNet50Backbone, SmallImageBackbone
from .backend import OpSet
from .decoder import Decoder, DecoderLayer, decode_boxes, encode_boxes
from .livip3d import LiViP3D, ModelConfig, build_model, detections, mean_lidar_weight
from .losses import assign_queries, clip_loss, frame_loss
from .pillar_encoder import PillarEncoder
from .prediction import MapFreeInteraction, TrajectoryDecoder
from .qgdf import QGDF, GateSchedule
from .tracking import TemporalMemoryAttention, Tracker, TrackState

__all__ = [
    "BEVBackbone", "BEVNeck", "Decoder", "DecoderLayer", "FPN", "GateSchedule", "ImageEncoder", "LiViP3D",
    "MapFreeInteraction", "ModelConfig", "OpSet", "PillarEncoder", "QGDF", "ResNet50Backbone", "SmallImageBackbone",
    "TemporalMemoryAttention", "TrackState", "Tracker", "TrajectoryDecoder", "assign_queries", "build_model",
    "clip_loss", "decode_boxes", "detections", "encode_boxes", "frame_loss", "mean_lidar_weight",
]
