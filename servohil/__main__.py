"""`python -m servohil` is the `servohil` console script."""

from servohil.cli import main

raise SystemExit(main())
