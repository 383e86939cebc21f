"""Writing results: every file is written whole or not at all (temporary file, then rename)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import pandas as pd

__all__ = ["OutputError", "prepare_out_dir", "atomic_write", "write_csv", "save_figure"]


class OutputError(OSError):
    """The output directory cannot be created or written."""


#: The temporary files of atomic_write: ".<target name>.<random>.tmp" beside the target.
TMP_GLOB = ".*.tmp"


def prepare_out_dir(path: str | Path) -> Path:
    """Create ``path`` if missing, check that files can be written there, and remove the
    temporary files a killed earlier command left behind (here and in its chunk store)."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-", delete=True)
        probe.close()
        for stale in [*out.glob(TMP_GLOB), *out.glob(f".chunks/*/{TMP_GLOB}")]:
            if stale.is_file():
                stale.unlink()
    except OSError as exc:
        raise OutputError(f"cannot write to output directory {out}: "
                          f"{exc.strerror or exc}") from None
    return out


def atomic_write(path: str | Path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file next to ``path``, then rename it over
    ``path``. A failure leaves no partial ``path`` behind."""
    target = Path(path)
    if target.is_dir():
        raise OutputError(f"cannot write {target}: a directory of that name is in the way")
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    except OSError as exc:
        raise OutputError(f"cannot write {target}: {exc.strerror or exc}") from None
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, target)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            raise OutputError(f"cannot write {target}: {exc.strerror or exc}") from None
        raise
    return target


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_csv(frame: pd.DataFrame, path: str | Path) -> Path:
    """Write a table as CSV (no index), atomically. Floats keep full precision."""
    return atomic_write(path, lambda tmp: frame.to_csv(tmp, index=False))


def save_figure(fig, path: str | Path, fmt: str = "png") -> Path:
    """Save a matplotlib figure atomically in ``fmt`` (png, svg or pdf)."""
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, dpi=130))
