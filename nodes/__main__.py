"""``python -m nodes ...`` is ``deepipc ...`` (useful before the console script is installed)."""

from nodes.cli import main

raise SystemExit(main())
