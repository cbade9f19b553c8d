"""Output files: whether new files can be written into a folder (tried, not guessed from
permission bits: root passes those; /proc, read-only mounts and ACLs still refuse), one probe
for every place that checks an output folder before work starts (config load, replay, fit,
refine); and the one npz writer of replay's POSES.npz and ``mocapd fit``'s OUT."""

from __future__ import annotations

import io
import os
import tempfile
import threading
import zipfile
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import MocapError

__all__ = ["foreign_file", "npz_path", "replace_atomically", "save_npz_deterministic", "same_file", "write_problem"]


def same_file(out: str | Path, other: str | Path | None) -> bool:
    """Whether the output path ``out`` names the file ``other`` (an input, a config): writing it
    would overwrite that file. Compared as resolved paths (``~``, ``..`` and links followed)."""
    return other is not None and Path(out).expanduser().resolve() == Path(other).expanduser().resolve()


def write_problem(folder: str | Path, create: bool = True) -> str | None:
    """Why a new file cannot be written into ``folder`` (the system's reason, e.g. "Permission
    denied"; callers name the folder and the option), or None.

    ``create``: make the folder (and its parents) first and write a temporary file in it.
    Without: leave nothing behind — an empty folder is made and removed in ``folder`` or,
    when it does not exist yet, in its nearest existing parent (so its creation would
    succeed)."""
    d = Path(folder)
    try:
        if create:
            d.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryFile(dir=d):
                pass
            return None
        p = d
        while not p.exists() and p.parent != p:
            p = p.parent
        if not p.is_dir():
            return f"{p} is not a folder"
        os.rmdir(tempfile.mkdtemp(prefix=".mocapd-check-", dir=p))
    except OSError as e:
        return str(e.strerror or e)
    return None


_MCAP_MAGIC = b"\x89MCAP0\r\n"  # (drivers.recording.MAGIC; not imported: that pulls in the mcap library)


def foreign_file(path: str | Path, writes: str, *, npz_members: tuple[str, ...] = (),
                 replace_own: bool = True) -> str | None:
    """What the file at ``path`` is when an output of kind ``writes`` ("mcap", "npz", "video" or
    "image")
    would destroy something of the user's there (a device node included: the writers' atomic
    rename would replace it); None when writing may go ahead: no file, an
    empty one, or (with ``replace_own``) one of the same kind (an MCAP recording; an npz holding
    every one of ``npz_members``; an MP4, AVI or MKV video; a PNG or JPEG image). Callers name
    the option and refuse."""
    p = Path(path).expanduser()
    try:
        if p.exists() and not p.is_file() and not p.is_dir():  # (the atomic rename replaced /dev/full)
            return "a device, pipe or socket"
        if not p.is_file() or p.stat().st_size == 0:
            return None
        with open(p, "rb") as f:
            head = f.read(512)
    except OSError as e:
        return f"unreadable ({e.strerror or e})"
    if head.startswith(_MCAP_MAGIC):
        return None if writes == "mcap" and replace_own else "an MCAP recording"
    if head.startswith(b"PK\x03\x04"):
        try:
            with zipfile.ZipFile(p) as z:
                names = sorted(n.removesuffix(".npy") for n in z.namelist())
        except (OSError, zipfile.BadZipFile):
            return "a damaged zip or npz"
        if writes == "npz" and replace_own and all(m in names for m in npz_members):
            return None
        return f"an npz with {', '.join(names[:6]) or 'no arrays'}" + (", ..." if len(names) > 6 else "")
    if head.startswith(b"\x89PNG") or head.startswith(b"\xff\xd8\xff"):
        return None if writes == "image" and replace_own else "an image"
    if head[4:8] == b"ftyp" or head.startswith(b"RIFF") or head.startswith(b"\x1a\x45\xdf\xa3"):
        return None if writes == "video" and replace_own else "a video"
    if b"\0" not in head and head.decode("utf-8", errors="replace").count("\ufffd") <= 1:
        return "a text file"
    return "a binary file"


def overwrite_refusal(option: str, path, what: str, own: str | None = None) -> str:
    """The message that refuses an output ``option`` naming ``path``, which holds ``what``
    (:func:`foreign_file`'s answer) instead of ``own``, the kind the option replaces."""
    return (f"{option} {path}: exists and is {what}" + (f", not {own}" if own else "")
            + f"; refusing to overwrite it (choose another {option})")


def npz_path(out: str | Path) -> Path:
    """The file an ``--out`` of an npz writer names: ``.npz`` appended when the name does not
    end in it (in any case), as the verbs print and write it (``mocapd fit``, ``keypoints``)."""
    p = Path(out).expanduser()
    return p if p.suffix.lower() == ".npz" else p.with_name(p.name + ".npz")


def replace_atomically(path: str | Path, write) -> Path:
    """``write(tmp)`` into a new temporary file beside ``path`` (a hidden name of this process
    and thread, created exclusively: no file of the user's is replaced on the way; the
    permissions a plain open() gives), then move it over ``path`` in one step. The temporary
    file is removed when ``write`` or the move fails. Raises what they raise."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    with open(tmp, "x"):  # FileExistsError rather than replacing a file of that name
        pass
    try:
        write(tmp)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def save_npz_deterministic(path: str | Path, arrays: dict) -> Path:
    """An .npz numpy can load, byte-identical for identical arrays (fixed zip
    dates, sorted members, stored uncompressed, no pickles)."""
    path = Path(path)

    def write(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
            for name in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(arrays[name]), allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.external_attr = 0o644 << 16
                z.writestr(info, buf.getvalue())

    try:
        replace_atomically(path, write)
    except OSError as e:
        raise MocapError(f"cannot write {path}: {e.strerror or e}") from e
    return path
