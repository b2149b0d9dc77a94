"""``python -m eval ...`` (``eval`` is a shell builtin, so the module form is the portable one)."""

from eval.cli import main

raise SystemExit(main())
