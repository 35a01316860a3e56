"""``python -m monitor.cli``: the same entry point as the ``spiralwatch`` console script."""

from monitor.cli import main

raise SystemExit(main())
