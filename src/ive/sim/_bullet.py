"""PyBullet, imported once without the build-time banner it writes to stderr.

Every module of `ive` imports PyBullet from here, so `ive explore` starts with its own banner
rather than "pybullet build time: ...". The banner is written from C at import, so it is hidden by
pointing file descriptor 2 at /dev/null for the import alone; where that is not possible the
import goes ahead and the banner shows.
"""

from __future__ import annotations

import os
import sys


def _import_quietly():
    if "pybullet" in sys.modules:
        import pybullet

        return pybullet
    try:
        sys.stderr.flush()
        saved = os.dup(2)
        devnull = os.open(os.devnull, os.O_WRONLY)
    except (OSError, AttributeError, ValueError):
        import pybullet

        return pybullet
    try:
        os.dup2(devnull, 2)
        import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return pybullet


pybullet = _import_quietly()

__all__ = ["pybullet"]
