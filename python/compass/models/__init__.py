"""Networks: modality encoders E_i, the aggregator G, prediction and projection heads."""

from compass.models.aggregator import BidirectionalConvGRU, ConvGRU, ConvGRUCell
from compass.models.encoders import MODALITY_CHANNELS, Resnet2d3dEncoder, create_encoder, list_encoders
from compass.models.heads import PredictionHead, ProjectionHead

__all__ = [
    "MODALITY_CHANNELS",
    "BidirectionalConvGRU",
    "ConvGRU",
    "ConvGRUCell",
    "PredictionHead",
    "ProjectionHead",
    "Resnet2d3dEncoder",
    "create_encoder",
    "list_encoders",
]
