"""The dataset registry: manifest, class registry, importers/exporters and DVC versioning.

Pure library (no Prefect). Import the submodules directly, e.g.
``from ml.dataset.versioning import DataRepo``.
"""
