"""colporf: refine COLMAP camera poses with a pose residual field (PoRF).

The public API is :func:`colporf.refine.main` and :func:`colporf.evaluate.evaluate`;
the command line (``colporf refine`` / ``colporf evaluate``) is a thin wrapper.
"""

import logging
import zlib  # noqa: F401  (before any pycolmap import; see below)

# pycolmap's wheel links zlib-ng statically, and the system libz.so.1 it pulls in (for
# libgfortran) gets its internal calls bound into that copy when pycolmap loads it first:
# every later zlib user (PNG writes by matplotlib/Pillow/OpenCV, zlib.compress) then corrupts
# the heap. Loading libz.so.1 first, through Python's zlib module (RTLD_NOW), binds it to itself.

__version__ = "0.1.0"

logger = logging.getLogger("colporf")
logger.addHandler(logging.NullHandler())


class ColporfError(Exception):
    """A problem with the user's input or run that deserves one clear line, not a traceback."""
