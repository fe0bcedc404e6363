"""``python -m casmom``: the ``casmom`` command."""

from .cli import main

raise SystemExit(main())
