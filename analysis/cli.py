"""The ``fg-refine`` entry point (``analysis.commands`` holds the commands).

Process-pool workers started with the spawn method import the parent's main script again, and
for ``fg-refine`` that script imports this module: so it imports nothing heavy itself, and a
worker that only computes chunks (``analysis.chunks``) starts without pandas or matplotlib.
"""

from __future__ import annotations

from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``fg-refine`` with ``argv`` (default: the command line); returns the exit status."""
    from .commands import main as run

    return run(argv)
