"""Output files of a command: checked before any work, written all-or-nothing.

Contract (the CLI's promise "nothing written or replaced on any failure"):

- :func:`check_outputs` validates every output path before anything is computed: not empty, not
  a directory, its parent an existing writable directory, all outputs distinct from each other
  and from every input file (same file through links included), and an allowed suffix.
- :class:`Staged` collects outputs as temporary files beside their targets (same folder, so the
  final :func:`os.replace` is atomic) and renames them only on :meth:`Staged.commit`; leaving the
  ``with`` block without committing (any exception) removes every temporary file, so existing
  files are never touched. Committed files get mode 0644.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from deepmp_edge.core.errors import InputError

__all__ = ["check_outputs", "Staged", "FILE_MODE"]

#: Mode of every committed output file (rw-r--r--), independent of the umask.
FILE_MODE = 0o644


def _same(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(
    outputs: Mapping[str, str | Path | None],
    inputs: Iterable[str | Path] = (),
    suffixes: Mapping[str, Sequence[str]] | None = None,
    new_folders: Sequence[str] = (),
) -> dict[str, Path]:
    """Validate output paths before any work; raise :class:`InputError` naming the option.

    Parameters
    ----------
    outputs : {option name: path or None}; None entries are skipped
    inputs : paths the command reads; no output may be one of them
    suffixes : {option name: allowed suffixes}, e.g. ``{"--plot": (".png",)}``
    new_folders : option names whose output is a folder to be created (it must not exist yet)

    Returns
    -------
    {option name: Path} of the outputs given.
    """
    checked: dict[str, Path] = {}
    for name, raw in outputs.items():
        if raw is None:
            continue
        if str(raw).strip() == "":
            raise InputError(f"{name}: expected a file path, got an empty string")
        p = Path(raw)
        if name in new_folders:
            if p.exists() or p.is_symlink():
                raise InputError(f"{name}: {p} exists; the output folder must be new")
        elif str(raw).endswith(os.sep) or p.is_dir():
            raise InputError(f"{name}: {p} is a directory, expected a file path")
        if p.exists() and not p.is_file():
            raise InputError(f"{name}: {p} exists and is not a regular file")
        parent = p.parent
        if not parent.exists():
            raise InputError(f"{name}: folder {parent} does not exist")
        if not parent.is_dir():
            raise InputError(f"{name}: {parent} is not a folder (a file is in the way)")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise InputError(f"{name}: folder {parent} is not writable")
        if p.exists() and not os.access(p, os.W_OK):
            raise InputError(f"{name}: {p} exists and is not writable")
        allowed = (suffixes or {}).get(name)
        if allowed and p.suffix.lower() not in allowed:
            raise InputError(f"{name}: expected a {' or '.join(allowed)} file, got {p.name!r}")
        for other, q in checked.items():
            if _same(p, q):
                raise InputError(f"{name} and {other} are the same file ({p}): give two different paths")
        for src in inputs:
            if _same(p, Path(src)):
                raise InputError(f"{name}: {p} is also an input file; it would be overwritten")
        checked[name] = p
    return checked


class Staged:
    """All-or-nothing output files (module docstring). Use as a context manager.

    >>> with Staged() as st:                      # doctest: +SKIP
    ...     st.write_bytes(out, data)
    ...     draw(st.temp(plot))                   # anything that writes a file by path
    ...     st.commit()
    """

    def __init__(self) -> None:
        self._pending: list[tuple[Path, Path]] = []  # (temporary, target)
        self._done = False

    def temp(self, target: str | Path) -> Path:
        """A fresh temporary path beside ``target`` with its suffix, renamed onto it at commit."""
        t = Path(target)
        fd, tmp = tempfile.mkstemp(prefix=f".{t.stem}.", suffix=f".tmp{t.suffix}", dir=t.parent)
        os.close(fd)
        self._pending.append((Path(tmp), t))
        return Path(tmp)

    def write_bytes(self, target: str | Path, data: bytes) -> None:
        """Stage ``data`` for ``target`` (written and fsynced now, renamed at commit)."""
        tmp = self.temp(target)
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())

    def commit(self) -> list[Path]:
        """Rename every staged file onto its target (mode 0644); returns the targets."""
        for tmp, _ in self._pending:
            if not tmp.is_file() or tmp.stat().st_size == 0:
                raise RuntimeError(f"staged output {tmp} was not written")
            os.chmod(tmp, FILE_MODE)
        for tmp, target in self._pending:
            os.replace(tmp, target)
        self._done = True
        return [t for _, t in self._pending]

    def discard(self) -> None:
        if self._done:
            return
        for tmp, _ in self._pending:
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
        self._pending.clear()

    def __enter__(self) -> "Staged":
        return self

    def __exit__(self, *exc: object) -> None:
        self.discard()
