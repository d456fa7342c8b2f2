"""Lazy imports of the optional `logs` extra: a missing package is one line naming the fix."""

import importlib

INSTALL_HINT = 'pip install -e ".[logs]" (or pip install "vke_jax[logs]")'


def require(module: str, what: str):
    """Import `module` or raise ValueError naming the `pip install` to run.

    Args:
        module: the module to import ("asammdf", "cantools", "can", "pint", "pyarrow").
        what: what needs it, for the message ("reading MDF files").

    Returns:
        The imported module.

    Example:
        >>> require("math", "arithmetic").sqrt(4.0)
        2.0
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ValueError(f"{what} needs the optional package {module!r}: {INSTALL_HINT}.") from None


__all__ = ["INSTALL_HINT", "require"]
