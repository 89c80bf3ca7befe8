"""Drop-in replacements of public model code on the livip3d ops (no retraining, same checkpoints).

`livip3d.compat.detr3d`: DETR3D's ``feature_sampling`` and ``Detr3DCrossAtten``, and
``swap_cross_attention(model)`` that puts ours in place of DETR3D's in an existing model.
"""
from .detr3d import Detr3DCrossAtten, feature_sampling, init_cross_attention, swap_cross_attention

__all__ = ["Detr3DCrossAtten", "feature_sampling", "init_cross_attention", "swap_cross_attention"]
