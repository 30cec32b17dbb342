"""Writing outputs safely: atomic files and folders, and output folders msjax owns (DESIGN §15).

Nothing a user owns is overwritten or mixed with msjax's output:

- Files are written atomically: `atomic_write(path, data)`, `atomic_open(path, mode)` and
  `atomic_path(path)` (for writers that take a path, e.g. `cv2.imwrite`, `savefig`) write a
  temporary sibling `<stem>.tmp-<pid>-<thread><suffix>` and `os.replace` it onto `path` only
  when the writer finished; a writer that raises (or Ctrl-C) leaves the old file, or none, and
  no partial file.
- Output folders carry a marker file `MARKER` (`.msjax-output.json`: command, msjax version).
  The rule (`check_output_dir`): a missing or empty folder is used; a non-empty folder carrying
  the marker of the same command is msjax's own earlier output and is replaced *as a whole*
  without any flag (so `msjax run` twice in a row just works); any other non-empty folder (no
  marker, or another command's) is refused with `OutputError` unless `overwrite=True`
  (`--overwrite`), and then it too is replaced as a whole. Replacing never touches `/`, the
  home folder, the current folder or a folder above it, or a folder holding one of the inputs.
- `atomic_dir(path, command=...)` builds a folder's new contents in a sibling
  `<name>.tmp-<pid>`, then swaps it into place (the earlier folder is renamed aside and
  removed), so an interrupted command leaves the earlier output intact and no stale file from
  an earlier run sits beside new ones. `prepare_output_dir` is the in-place variant for
  commands that write progressively and may resume (`msjax train`). Another msjax output
  inside the folder (a sub-folder with its own marker, e.g. `msjax train`'s default
  `msjax-out/train/MODEL` inside `msjax run`'s `msjax-out`) is kept when the folder is replaced.
- Single output files (`check_output_file`): never one of the inputs (compared with
  `os.path.samefile`, even with `overwrite=True`), never an existing folder, and an existing
  file is replaced only when msjax wrote it (`is_own_file`: JSON with a top-level `"msjax"`
  key, see `mark_json`; PNG with an `msjax` tEXt chunk, see `mark_png`) or with `overwrite`.
- Caches report a corrupt entry with one `CacheWarning` (`warn_corrupt`), delete and rebuild it.

All checks raise `msjax.errors.OutputError` whose message starts with the option and path
(`"--out msjax-out: ..."`); the command line prints it on one line and exits with code 2.
"""

import contextlib
import json
import os
import pathlib
import shutil
import struct
import threading
import warnings
import zlib
from collections.abc import Iterable, Iterator
from typing import IO, Any

from msjax.errors import OutputError

MARKER = ".msjax-output.json"
"""Name of the marker file of a folder written by msjax (JSON: command, version)."""

PathLike = str | os.PathLike


class CacheWarning(UserWarning):
    """A cache entry was corrupt (truncated, garbage, unreadable); it is deleted and rebuilt."""


def warn_corrupt(path: PathLike, problem: str) -> None:
    """Say once, as a `CacheWarning`, that the cache entry `path` is corrupt and is rebuilt."""
    warnings.warn(f"corrupt cache entry {path} ({problem}); rebuilding it", CacheWarning,
                  stacklevel=3)  # fmt: skip


def _version() -> str:
    from msjax.version import __version__

    return __version__


def _tmp_sibling(path: pathlib.Path) -> pathlib.Path:
    # Unique per process and thread (front-end threads may write the same cache entry); the
    # suffix is kept so that writers choosing a format from the extension still work.
    return path.with_name(f"{path.stem}.tmp-{os.getpid()}-{threading.get_ident()}{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[pathlib.Path]:
    """A temporary path beside `path`; renamed onto `path` when the block ends without error.

    For writers that take a file name (`cv2.imwrite`, `Figure.savefig`, `np.savez`). The
    temporary file has the same suffix. On an exception (Ctrl-C included) it is removed and
    `path` is left as it was. The folder of `path` is created.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_sibling(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_open(
    path: PathLike, mode: str = "w", *, encoding: str | None = "utf-8", fsync: bool = False
) -> Iterator[IO[Any]]:
    """`open(path, mode)` on a temporary sibling, renamed onto `path` on success.

    Args:
        path: the file to (re)place.
        mode: "w" or "wb" (also "x"/"xb", which then refuse an existing `path`).
        encoding: of text modes (ignored for binary ones).
        fsync: flush to disk before the rename (checkpoints).
    """
    if not set(mode) <= set("wxbt") or mode[0] not in "wx":
        raise ValueError(f"atomic_open: mode must be a write mode ('w', 'wb'), got {mode!r}")
    path = pathlib.Path(path)
    if "x" in mode and path.exists():
        raise FileExistsError(f"{path}: exists")
    with atomic_path(path) as tmp:
        with open(tmp, mode.replace("x", "w"), encoding=None if "b" in mode else encoding) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())


def atomic_write(path: PathLike, data: bytes | str, *, fsync: bool = False) -> pathlib.Path:
    """Write `data` (bytes, or str as UTF-8) to `path` atomically; returns `path`."""
    with atomic_open(path, "wb" if isinstance(data, bytes) else "w", fsync=fsync) as f:
        f.write(data)
    return pathlib.Path(path)


# --- files msjax wrote ----------------------------------------------------------------------


def mark_json(obj: dict[str, Any], command: str) -> dict[str, Any]:
    """`obj` with the top-level `"msjax": {"command", "version"}` key `is_own_file` looks for."""
    return {**obj, "msjax": {"command": command, "version": _version()}}


_PNG = b"\x89PNG\r\n\x1a\n"
_RRD = b"RRF2"
RRD_APPLICATION = "msjax-run"
"""The application id of the Rerun recordings msjax writes (`msjax run --rerun`)."""
# The id as the recording's first message (its store info, protobuf, uncompressed) holds it.
RRD_APPLICATION_TAG = b"\x0a" + bytes([len(RRD_APPLICATION)]) + RRD_APPLICATION.encode()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def mark_png(data: bytes, command: str) -> bytes:
    """PNG bytes with a tEXt chunk `msjax` = command inserted after the header (IHDR)."""
    if not data.startswith(_PNG) or data[12:16] != b"IHDR":
        raise ValueError("mark_png: not a PNG")
    end = 8 + 8 + struct.unpack(">I", data[8:12])[0] + 4
    return data[:end] + _png_chunk(b"tEXt", b"msjax\0" + command.encode()) + data[end:]


def _png_marked(path: pathlib.Path) -> bool:
    with open(path, "rb") as f:
        if f.read(8) != _PNG:
            return False
        while True:
            head = f.read(8)
            if len(head) < 8:
                return False
            size, kind = struct.unpack(">I", head[:4])[0], head[4:]
            if kind in (b"IDAT", b"IEND"):
                return False
            body = f.read(size + 4)
            if kind == b"tEXt" and body[:size].startswith(b"msjax\0"):
                return True


def is_own_file(path: PathLike) -> bool:
    """Whether the file at `path` was written by msjax (a JSON object with a top-level "msjax"
    key, `mark_json`; a PNG with an msjax tEXt chunk, `mark_png`; or a Rerun recording whose
    application id is `RRD_APPLICATION`, `msjax.studies.viewer`). Reads only the file."""
    path = pathlib.Path(path)
    try:
        with open(path, "rb") as f:
            start = f.read(8)
        if start == _PNG:
            return _png_marked(path)
        if start[:4] == _RRD:  # a Rerun recording: its application id, in the first message
            with open(path, "rb") as f:
                return RRD_APPLICATION_TAG in f.read(1024)
        if start.lstrip()[:1] == b"{" and path.stat().st_size < 64 * 2**20:
            obj = json.loads(path.read_text(encoding="utf-8"))
            return isinstance(obj, dict) and isinstance(obj.get("msjax"), dict)
    except (OSError, ValueError):
        pass
    return False


# --- checks -----------------------------------------------------------------------------------


def _check_parent(path: pathlib.Path, what: str, shown: PathLike) -> None:
    """The nearest existing folder above `path` must be a writable folder."""
    parent = path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{what} {shown}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {shown}: cannot write in {parent} (permission denied)")


def _same(a: PathLike, b: PathLike) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def is_inside(inner: PathLike, outer: PathLike) -> bool:
    """Whether `inner` is `outer` or lies below it (real paths, symbolic links resolved)."""
    inner_r, outer_r = os.path.realpath(inner), os.path.realpath(outer)
    return inner_r == outer_r or inner_r.startswith(outer_r.rstrip(os.sep) + os.sep)


def check_output_file(
    path: PathLike,
    *,
    what: str = "output",
    inputs: Iterable[PathLike | None] = (),
    overwrite: bool = False,
) -> pathlib.Path:
    """Check, before any work, that `path` may be written as an output file; returns it.

    Args:
        path: the output file.
        what: the option that names it in messages (e.g. "--json").
        inputs: the command's input files or folders (None entries are skipped): `path` is
            never one of them, nor inside an input folder.
        overwrite: allow replacing an existing file msjax did not write.

    Raises:
        OutputError: `path` is a folder, an input, inside an input folder, its folder cannot
            be created, or it exists, was not written by msjax and `overwrite` is False.
    """
    p = pathlib.Path(path)
    if p.is_dir():
        raise OutputError(f"{what} {path}: is a folder; give a file name")
    _check_parent(p, what, path)
    for inp in inputs:
        if inp is None:
            continue
        if (p.exists() and _same(p, inp)) or (os.path.isdir(inp) and is_inside(p, inp)):
            raise OutputError(f"{what} {path}: is the input {inp}; an input is never an output")
    if p.exists():
        if not os.access(p, os.W_OK):
            raise OutputError(f"{what} {path}: exists and is not writable")
        if not overwrite and not is_own_file(p):
            raise OutputError(
                f"{what} {path}: exists and msjax did not write it; pass --overwrite to "
                "replace it, or choose another name"
            )
    return p


def read_marker(path: PathLike) -> dict[str, Any] | None:
    """The parsed marker (`MARKER`) of folder `path`, or None when it has none (or garbage)."""
    try:
        obj = json.loads((pathlib.Path(path) / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) and isinstance(obj.get("command"), str) else None


def _protected(path: pathlib.Path) -> bool:
    real = os.path.realpath(path)
    if real in (os.path.realpath(os.sep), os.path.realpath(pathlib.Path.home())):
        return True
    return is_inside(os.getcwd(), real)


def check_output_dir(
    path: PathLike,
    *,
    command: str,
    overwrite: bool = False,
    inputs: Iterable[PathLike | None] = (),
    what: str = "--out",
) -> pathlib.Path:
    """Check, before any work, that folder `path` may receive `msjax <command>`'s output.

    The rule of the module note: missing or empty -> fine; non-empty with this command's
    marker -> fine (it is replaced as a whole); other non-empty -> only with `overwrite`.
    Changes nothing on disk. Returns `path` as a `Path`.

    Raises:
        OutputError: `path` is a file; its folder cannot be created; it is not writable; it
            holds (or is) an input, or lies inside an input folder; it is non-empty and not
            this command's own earlier output and `overwrite` is False; or it would be
            replaced and is `/`, the home folder, the current folder or a folder above it.
    """
    p = pathlib.Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {path}: is a file, not a folder")
    _check_parent(p, what, path)
    for inp in inputs:
        if inp is not None and (os.path.exists(inp) and is_inside(inp, p)):
            raise OutputError(f"{what} {path}: holds the input {inp}; choose another folder")
        if inp is not None and os.path.isdir(inp) and is_inside(p, inp):
            # Output written into an input folder mixes with (and a later run reads) the input.
            raise OutputError(f"{what} {path}: is inside the input folder {inp}; an input is "
                              "never an output, choose another folder")  # fmt: skip
    if not p.is_dir():
        return p
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {path}: is not writable")
    if _protected(p):
        raise OutputError(
            f"{what} {path}: is the home folder, the current folder or one above it, which "
            "msjax never replaces; choose a folder of its own"
        )
    with os.scandir(p) as entries:
        if not any(entries):
            return p
    marker = read_marker(p)
    if marker is None or marker["command"] != command:
        if not overwrite:
            whose = ("a non-empty folder msjax did not write" if marker is None
                     else f"the output of `msjax {marker['command']}`")  # fmt: skip
            raise OutputError(
                f"{what} {path}: is {whose}; pass --overwrite to replace it as a whole, or "
                "choose another folder"
            )
    return p


def nested_outputs(folder: PathLike) -> list[pathlib.Path]:
    """Sub-folders of `folder` (not `folder` itself) that carry a marker: other msjax outputs
    written inside it (e.g. `msjax-out/train/flow` inside `msjax run`'s `msjax-out`). Replacing
    `folder` as a whole keeps them (they belong to another run). Paths relative to `folder`."""
    root = pathlib.Path(folder)
    found = []
    for here, dirs, names in os.walk(root):
        if MARKER in names and pathlib.Path(here) != root:
            found.append(pathlib.Path(here).relative_to(root))
            dirs.clear()  # not below another output
    return found


def _clear(folder: pathlib.Path, keep: list[pathlib.Path]) -> None:
    """Remove everything in `folder` except the relative paths `keep` (and their parents)."""
    with os.scandir(folder) as entries:
        listed = list(entries)
    for entry in listed:
        rel = pathlib.Path(entry.name)
        inner = [k.relative_to(rel) for k in keep if k.parts[0] == entry.name]
        if inner and rel in keep:
            continue
        if inner and entry.is_dir(follow_symlinks=False):
            _clear(pathlib.Path(entry.path), inner)
        elif entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path)
        else:
            os.unlink(entry.path)


def _write_marker(folder: pathlib.Path, command: str) -> None:
    text = json.dumps({"command": command, "version": _version()}) + "\n"
    atomic_write(folder / MARKER, text)


@contextlib.contextmanager
def atomic_dir(
    path: PathLike,
    *,
    command: str,
    overwrite: bool = False,
    inputs: Iterable[PathLike | None] = (),
    what: str = "--out",
) -> Iterator[pathlib.Path]:
    """A fresh sibling folder `<name>.tmp-<pid>` to fill; swapped into `path` on success.

    Checks `path` with `check_output_dir` (again: the command should already have checked it
    before its work). When the block ends without error the marker is written and the folder
    replaces `path` as a whole (an earlier `path` is renamed aside, then removed; other msjax
    outputs inside it, `nested_outputs`, are moved into the new folder); on an exception
    (Ctrl-C included) the temporary folder is removed and `path` is untouched.
    """
    target = check_output_dir(path, command=command, overwrite=overwrite, inputs=inputs,
                              what=what)  # fmt: skip
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f"{target.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        _write_marker(tmp, command)
        if target.is_dir():
            for rel in nested_outputs(target):
                if not (tmp / rel).exists():
                    (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                    os.rename(target / rel, tmp / rel)
            old = target.with_name(f"{target.name}.old-{os.getpid()}")
            if old.exists():
                shutil.rmtree(old)
            os.rename(target, old)
            os.rename(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def prepare_output_dir(
    path: PathLike,
    *,
    command: str,
    overwrite: bool = False,
    keep: bool = False,
    inputs: Iterable[PathLike | None] = (),
    what: str = "--out",
) -> pathlib.Path:
    """Make `path` an (emptied) output folder of `msjax <command>` in place; returns it.

    For commands that write into the folder as they go (checkpoints). Checks with
    `check_output_dir`, creates the folder, removes everything in it (the earlier output is
    replaced as a whole) unless `keep` (resuming from what is there), and writes the marker.
    """
    p = check_output_dir(path, command=command, overwrite=overwrite, inputs=inputs, what=what)
    p.mkdir(parents=True, exist_ok=True)
    if not keep:
        _clear(p, nested_outputs(p))
    _write_marker(p, command)
    return p


__all__ = [
    "MARKER", "RRD_APPLICATION", "RRD_APPLICATION_TAG", "CacheWarning", "atomic_dir",
    "atomic_open", "atomic_path", "atomic_write", "check_output_dir", "check_output_file",
    "is_inside", "is_own_file", "mark_json", "mark_png", "nested_outputs", "prepare_output_dir",
    "read_marker", "warn_corrupt",
]  # fmt: skip
