"""colporf: refine COLMAP camera poses with a pose residual field (PoRF).

The public API is :func:`colporf.refine.main` and :func:`colporf.evaluate.evaluate`;
the command line (``colporf refine`` / ``colporf evaluate``) is a thin wrapper.
"""

import logging

__version__ = "0.1.0"

logger = logging.getLogger("colporf")
logger.addHandler(logging.NullHandler())


class ColporfError(Exception):
    """A problem with the user's input or run that deserves one clear line, not a traceback."""
