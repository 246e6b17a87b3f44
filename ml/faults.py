"""Named fault-injection points, for the reliability tests (a pulled plug at a chosen moment).

``OBJREG_FAILPOINT=data-write`` (comma-separated names) makes the process SIGKILL itself when it
reaches ``failpoint("data-write")``: no ``finally``, no ``atexit``, exactly what a crash or a
power cut leaves. Unset (the normal case) a failpoint is one environment lookup.

The points, in the order a registration passes them:

``ingest``        half of the capture files are validated and staged;
``label``         the views are labelled, flagged ones not yet quarantined;
``data-write``    the new views are in ``data/``, not yet versioned (``dvc add``);
``data-versioned`` ``data.dvc`` names the new version, not yet pushed or committed to git;
``train``         training wrote a periodic checkpoint (``last.pt``);
``register``      the model version exists in the registry, no alias set yet.
"""

from __future__ import annotations

import os
import signal

ENV = "OBJREG_FAILPOINT"
POINTS = ("ingest", "label", "data-write", "data-versioned", "train", "register")


def failpoint(name: str) -> None:
    """SIGKILL this process here when ``name`` is listed in ``$OBJREG_FAILPOINT``."""
    wanted = os.environ.get(ENV)
    if wanted and name in wanted.split(","):
        os.kill(os.getpid(), signal.SIGKILL)
