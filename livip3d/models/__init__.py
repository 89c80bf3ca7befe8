"""Li-ViP3D++ modules written on livip3d.ops."""
from .pillar_encoder import PillarEncoder

__all__ = ["PillarEncoder"]
