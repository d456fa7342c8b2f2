"""`python -m vke_jax` is the `vke` command."""

from .cli import main

raise SystemExit(main())
