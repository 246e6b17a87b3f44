"""The detector: torchvision Faster R-CNN with named backbones, the paper's conv head, class
addition that leaves old classes untouched, and safe checkpoints.

Public API::

    build_detector(classes, model_params) -> Detector
    add_class(detector, name) -> Detector
    save_checkpoint(detector, path, extra) -> sidecar path
    load_checkpoint(path) -> Detector
"""

from ml.detector.backbones import BACKBONES, BackboneError, build_backbone
from ml.detector.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_sidecar,
    save_checkpoint,
    sidecar_path,
)
from ml.detector.heads import HEADS, ConvBoxHead, ConvPredictor, LinearPredictor, ObjregRoIHeads
from ml.detector.model import ClassListError, Detector, add_class, build_detector

__all__ = [
    "BACKBONES",
    "HEADS",
    "BackboneError",
    "CheckpointError",
    "ClassListError",
    "ConvBoxHead",
    "ConvPredictor",
    "Detector",
    "LinearPredictor",
    "ObjregRoIHeads",
    "add_class",
    "build_backbone",
    "build_detector",
    "load_checkpoint",
    "read_sidecar",
    "save_checkpoint",
    "sidecar_path",
]
