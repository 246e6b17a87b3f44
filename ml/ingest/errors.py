"""The one exception of :mod:`ml.ingest`."""

from __future__ import annotations


class IngestError(ValueError):
    """Bad input that stops an ingest: a bad label, an unusable captures folder or camera, or too
    few good images. The message is one line and names the problem (and the file or key)."""
