"""Model blocks of the semantic edge inference system (torchvision-style builders)."""

from .compressor import Compressor, DeviceCompressors, normalize_power
from .decoder import Decoder
from .extractor import FEATURE_DIMS, WeightsError, build_extractor, preprocess
from .system import EdgeInferenceSystem, make_channel

__all__ = [
    "Compressor", "DeviceCompressors", "normalize_power", "Decoder", "FEATURE_DIMS", "WeightsError",
    "build_extractor", "preprocess", "EdgeInferenceSystem", "make_channel",
]
