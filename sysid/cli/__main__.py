"""``python -m sysid.cli``: the ``sysid`` command."""

from . import main

raise SystemExit(main())
