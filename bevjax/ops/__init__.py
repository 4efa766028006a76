"""Device ops: the bilinear sampling primitive and multi-scale deformable attention."""

from bevjax.ops.deformable import bilinear_sample, multi_scale_deformable_attention

__all__ = ["bilinear_sample", "multi_scale_deformable_attention"]
