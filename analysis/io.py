"""Writing results: every file is written whole or not at all (temporary file, then rename)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pandas is imported where a table is read (a command's start stays light)
    import pandas as pd

__all__ = ["OutputError", "prepare_out_dir", "atomic_write", "write_csv", "write_table",
           "read_table", "TABLE_FORMATS", "save_figure"]

#: How tables are written: CSV (full float precision) or Parquet (the same columns and dtypes,
#: through pyarrow: the ``parquet`` extra).
TABLE_FORMATS = ("csv", "parquet")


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


def _parquet_engine() -> None:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise OutputError('Parquet tables need pyarrow: pip install ".[parquet]"') from None


def write_table(frame: pd.DataFrame, stem: str | Path, fmt: str = "csv") -> Path:
    """Write ``frame`` as ``stem.csv`` or ``stem.parquet`` (TABLE_FORMATS), atomically."""
    if fmt not in TABLE_FORMATS:
        raise OutputError(f"table format must be one of {', '.join(TABLE_FORMATS)}, got {fmt!r}")
    path = Path(f"{stem}.{fmt}")
    if fmt == "csv":
        return write_csv(frame, path)
    _parquet_engine()
    return atomic_write(path, lambda tmp: frame.to_parquet(tmp, index=False))


def read_table(stem: str | Path) -> pd.DataFrame:
    """Read ``stem.csv`` or ``stem.parquet`` (whichever exists; a path with its suffix works
    too); OutputError when neither can be read."""
    import pandas as pd

    stem = Path(stem)
    candidates = [stem] if stem.suffix in (".csv", ".parquet") else \
        [stem.with_name(f"{stem.name}.{fmt}") for fmt in TABLE_FORMATS]
    for path in candidates:
        if path.is_file():
            try:
                if path.suffix == ".parquet":
                    _parquet_engine()
                    return pd.read_parquet(path)
                return pd.read_csv(path)
            except (OSError, ValueError) as exc:  # damaged, or not a table
                raise OutputError(f"cannot read {path}: {exc}") from None
    raise OutputError(f"cannot read {candidates[0]}: no such table (.csv or .parquet)")


def save_figure(fig, path: str | Path, fmt: str = "png") -> Path:
    """Save a matplotlib figure atomically in ``fmt`` (png, svg or pdf)."""
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, dpi=130))
