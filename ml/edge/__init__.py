"""The edge runtime: an export bundle run with onnxruntime + numpy only (torch is not imported).

Public API::

    EdgeDetector(bundle_dir, precision="fp32" | "int8").detect(rgb_uint8_hwc) -> Detections
    read_manifest(bundle_dir) -> dict
    read_rgb(path) -> uint8 [H, W, 3]
"""

from ml.edge.runtime import BundleError, Detections, EdgeDetector, read_manifest, read_rgb

__all__ = ["BundleError", "Detections", "EdgeDetector", "read_manifest", "read_rgb"]
