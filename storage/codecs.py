"""Format-level integrity checks, run when an artifact is sealed and when it is verified.

A hash proves the bytes are the ones written; these prove the writer finished: an ``.npz``
must have its zip central directory, an ``.mcap`` its footer and summary. A stage that died
half-way through a file can therefore never commit it.
"""
from __future__ import annotations

import zipfile
from pathlib import Path

from storage.errors import CorruptArtifactError


def check_npz(path: Path) -> None:
    try:
        with zipfile.ZipFile(path) as z:
            if not z.namelist():
                raise CorruptArtifactError(f"{path.name}: empty npz archive")
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise CorruptArtifactError(f"{path.name}: not a complete npz ({e}); the writer did not finish") from None


def check_mcap(path: Path) -> None:
    from mcap.reader import make_reader  # only when an MCAP is present

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception as e:  # the reader raises several types for a missing or garbled footer
        raise CorruptArtifactError(f"{path.name}: MCAP without a valid footer ({type(e).__name__}); the writer did not finish") from None
    if summary is None:
        raise CorruptArtifactError(f"{path.name}: MCAP without a summary section; the writer did not finish")


CHECKS = {".npz": check_npz, ".mcap": check_mcap}


def check_file(path: Path) -> None:
    check = CHECKS.get(path.suffix)
    if check is not None:
        check(path)
