"""``python -m colmap_multimatch``: the ``colmap-multimatch`` command."""

from .cli import run

run()
