"""`python -m servohil` is the `servohil` console script."""

from servohil.commands.cli import main

raise SystemExit(main())
