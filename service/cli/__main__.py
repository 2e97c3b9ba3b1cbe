"""``python -m service.cli``: the same as ``pinspect``."""

from service.cli import main

raise SystemExit(main())
