"""Output paths: directories and files checked writable before any work starts."""

import os


def ensure_writable_dir(path: str) -> str:
    """Create directory `path` if needed and check that it can be written; return it.

    Raises:
        ValueError: naming the directory when it cannot be created or written.
    """
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create output directory {path!r}: {err.strerror}.") from err
    if not os.access(path, os.W_OK):
        raise ValueError(f"output directory {path!r} is not writable.")
    return path


def ensure_writable_file(path: str) -> str:
    """Check that file `path` can be created (its directory exists or is made); return it."""
    parent = os.path.dirname(os.path.abspath(path))
    ensure_writable_dir(parent)
    return path
