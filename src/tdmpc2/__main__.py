"""``python -m tdmpc2`` -> the command line."""

from .cli import main

raise SystemExit(main())
