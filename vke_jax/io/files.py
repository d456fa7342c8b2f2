"""Output paths: directories and files checked writable before any work starts, and files
written atomically (a failure or Ctrl-C mid-write leaves the old file, or none, never half
of a new one)."""

import contextlib
import os
import shutil
import tempfile
import tomllib


def ensure_writable_dir(path: str) -> str:
    """Create directory `path` if needed and check that it can be written; return it.

    Raises:
        ValueError: naming the directory when it cannot be created or written.
    """
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        raise ValueError(
            f"cannot create output directory {path!r}: {err.strerror}; choose another --out."
        ) from err
    if not os.access(path, os.W_OK):
        raise ValueError(
            f"output directory {path!r} is not writable; choose another --out (or change its "
            "permissions)."
        )
    return path


def ensure_writable_file(path: str) -> str:
    """Check that file `path` can be created (its directory exists or is made); return it.

    Raises:
        ValueError: `path` is a directory, or its directory cannot be made or written.
    """
    if os.path.isdir(path):
        raise ValueError(
            f"output file {path!r} is a directory; name a file, e.g. "
            f"{os.path.join(path, 'out.csv')!r}."
        )
    parent = os.path.dirname(os.path.abspath(path))
    ensure_writable_dir(parent)
    return path


def _file_mode(path: str) -> int:
    """The permission bits `path` has, or that a new file gets under the process's umask."""
    try:
        return os.stat(path).st_mode & 0o777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "w", **kwargs):
    """Open a temporary file next to `path` for writing; on success it replaces `path`.

    If the block raises (or is interrupted), the temporary file is removed and `path` is
    left as it was: a reader never sees a truncated, valid-looking file.

    Args:
        path: the file to write. mode: "w" or "wb". **kwargs: passed to `open` (e.g.
            `newline=""` for CSV).

    Example:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "out.txt")
        >>> with atomic_open(path) as handle:
        ...     _ = handle.write("done")
        >>> open(path).read()
        'done'
    """
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, mode, **kwargs) as handle:
            yield handle
        # mkstemp makes the file private (0600): give it the mode a plain open would.
        os.chmod(tmp, _file_mode(path))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


@contextlib.contextmanager
def staged_dir(path: str):
    """Stage a command's output files in a temporary folder next to `path`, then move them in.

    The block writes its files into the yielded folder (a hidden sibling of `path` on the
    same file system). If the block succeeds, each file is moved into `path` with
    `os.replace` (the folder is created if needed; other files in it are left alone) and
    the temporary folder is removed. If it raises (or is interrupted), the temporary
    folder is removed and `path` is left exactly as it was: no mix of old and new files
    after a failure while writing. The moves themselves take microseconds per file; only a
    kill during them can leave some files new and some old (each file is still whole).

    Args:
        path: the output folder.

    Yields:
        The temporary folder to write into.

    Example:
        >>> import os, tempfile
        >>> out = os.path.join(tempfile.mkdtemp(), "results")
        >>> with staged_dir(out) as stage:
        ...     _ = open(os.path.join(stage, "a.txt"), "w").write("a")
        >>> sorted(os.listdir(out))
        ['a.txt']
    """
    path = os.path.abspath(path)
    parent = os.path.dirname(path)
    ensure_writable_dir(parent)
    stage = tempfile.mkdtemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=parent)
    try:
        yield stage
        ensure_writable_dir(path)
        for root, _, files in os.walk(stage):
            target = os.path.join(path, os.path.relpath(root, stage))
            os.makedirs(target, exist_ok=True)
            for name in files:
                os.replace(os.path.join(root, name), os.path.join(target, name))
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def read_toml(path: str, what: str) -> dict:
    """The tables of a TOML file; `what` names the file in messages (e.g. "vehicle file").

    Raises:
        ValueError: a missing or unparsable file, naming it.
    """
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise ValueError(f"{what} {path!r} does not exist.") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{what} {path!r} is not valid TOML: {err}.") from None
