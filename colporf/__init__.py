"""colporf: refine COLMAP camera poses with a pose residual field (PoRF).

The public API is :func:`colporf.refine.main` and :func:`colporf.evaluate.evaluate`;
the command line (``colporf refine`` / ``colporf evaluate``) is a thin wrapper.
"""

import logging
import os
import zlib  # noqa: F401  (before any pycolmap import; see below)

# PyTorch's CPU allocator backs its large blocks (>= 2 MB) with transparent huge pages: the dense
# grid's gradient is a fresh 34 MB block every iteration, and faulting it in 4 kB pages took a
# quarter of a CPU iteration (bundled scene, 1 thread: 203 -> 163 ms an iteration, 84 -> 49 ms of
# it the fixed part). A value the user set is kept; torch reads it when it allocates.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

# pycolmap's wheel links zlib-ng statically, and the system libz.so.1 it pulls in (for
# libgfortran) gets its internal calls bound into that copy when pycolmap loads it first:
# every later zlib user (PNG writes by matplotlib/Pillow/OpenCV, zlib.compress) then corrupts
# the heap. Loading libz.so.1 first, through Python's zlib module (RTLD_NOW), binds it to itself.

import signal  # noqa: E402
import threading  # noqa: E402

import pycolmap as _pycolmap  # noqa: E402,F401

# pycolmap (glog) installs a C-level SIGTERM handler that prints a stack trace with malloc: a
# SIGTERM that lands inside malloc (while torch loads, say) then deadlocks the process for good
# (seen in the fuzz campaign). Re-applying Python's own view of the handler (the default, unless
# the embedding program set one) removes it; colporf refine installs its own for clean stops.
_handler = signal.getsignal(signal.SIGTERM)  # None: one set outside Python, left alone
if _handler is not None and threading.current_thread() is threading.main_thread():
    signal.signal(signal.SIGTERM, _handler)

__version__ = "0.2.0"

logger = logging.getLogger("colporf")
logger.addHandler(logging.NullHandler())


class ColporfError(Exception):
    """A problem with the user's input or run that deserves one clear line, not a traceback."""
