"""``python -m scanctl.cli``: the same as ``scanctl``."""

from scanctl.cli.main import main

raise SystemExit(main())
