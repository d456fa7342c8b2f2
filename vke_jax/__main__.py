"""`python -m vke_jax` is the `vke` command."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
