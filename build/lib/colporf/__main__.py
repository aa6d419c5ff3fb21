"""``python -m colporf``: the same command line as ``colporf``."""

from .cli import run

run()
