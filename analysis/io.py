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


def prepare_out_dir(path: str | Path) -> Path:
    """Create ``path`` if missing and check that files can be written there."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-", delete=True)
        probe.close()
    except OSError as exc:
        raise OutputError(f"cannot write to output directory {out}: "
                          f"{exc.strerror or exc}") from None
    return out


def atomic_write(path: str | Path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file next to ``path``, then rename it over
    ``path``. A failure leaves no partial ``path`` behind."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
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
