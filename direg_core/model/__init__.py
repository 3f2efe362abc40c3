"""The FCGF-style descriptor network and batched feature extraction."""

from direg_core.model.features import extract_features
from direg_core.model.resunet import ResUNet, build_model

__all__ = ["ResUNet", "build_model", "extract_features"]
