"""``python -m analysis`` is the ``fg-refine`` command."""

from .cli import main

raise SystemExit(main())
