"""Graph convolution layers."""

from mdgd_pyg.nn.conv.confidence_attention import ConfidenceAttentionConv

__all__ = ["ConfidenceAttentionConv"]
