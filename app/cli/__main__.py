"""``python -m app.cli``: the same as ``atgp``."""

from app.cli.main import main

raise SystemExit(main())
