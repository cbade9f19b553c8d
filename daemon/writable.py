"""Output files: whether new files can be written into a folder (tried, not guessed from
permission bits: root passes those; /proc, read-only mounts and ACLs still refuse), one probe
for every place that checks an output folder before work starts (config load, replay, fit,
refine); and the one npz writer of replay's POSES.npz and ``mocapd fit``'s OUT. An image
mocapd writes can carry a mark (:func:`mark_image`), by which :func:`foreign_file` tells an
earlier one of them from a user's image of the same name."""

from __future__ import annotations

import errno
import io
import os
import struct
import tempfile
import threading
import zipfile
import zlib
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import MocapError

__all__ = ["foreign_file", "image_marked", "mark_image", "npz_path", "replace_atomically", "save_npz_deterministic", "same_file", "write_marked_image", "write_problem"]


def same_file(out: str | Path, other: str | Path | None) -> bool:
    """Whether the output path ``out`` names the file ``other`` (an input, a config): writing it
    would overwrite that file. Compared as resolved paths (``~``, ``..`` and links followed)."""
    return other is not None and Path(out).expanduser().resolve() == Path(other).expanduser().resolve()


def write_problem(folder: str | Path, create: bool = True, full_ok: bool = False) -> str | None:
    """Why a new file cannot be written into ``folder`` (the system's reason, e.g. "Permission
    denied"; callers name the folder and the option), or None.

    ``create``: make the folder (and its parents) first and write a temporary file in it.
    Without: leave nothing behind — an empty folder is made and removed in ``folder`` or,
    when it does not exist yet, in its nearest existing parent (so its creation would
    succeed). ``full_ok``: a disk or quota that is full is no problem (the daemon's config
    check: a fault of the moment, which its writers report and retry, not of the config)."""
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
        if full_ok and e.errno in (errno.ENOSPC, errno.EDQUOT):
            return None
        return str(e.strerror or e)
    return None


_MCAP_MAGIC = b"\x89MCAP0\r\n"  # (drivers.recording.MAGIC; not imported: that pulls in the mcap library)


def foreign_file(path: str | Path, writes: str, *, npz_members: tuple[str, ...] = (),
                 replace_own: bool = True, image_mark: str | None = None) -> str | None:
    """What the file at ``path`` is when an output of kind ``writes`` ("mcap", "npz", "video" or
    "image")
    would destroy something of the user's there (a device node included: the writers' atomic
    rename would replace it); None when writing may go ahead: no file, an
    empty one, or (with ``replace_own``) one of the same kind (an MCAP recording; an npz holding
    every one of ``npz_members``; an MP4, AVI or MKV video; a PNG or JPEG image, or with
    ``image_mark`` only an image that carries that mark, see :func:`mark_image`). Callers name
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
    if (fmt := _image_format(head)) is not None:
        if writes == "image" and replace_own and (
                image_marked(p, image_mark) if image_mark is not None else fmt in ("png", "jpeg")):
            return None
        return "an image"
    if head[4:8] == b"ftyp" or head.startswith(b"RIFF") or head.startswith(b"\x1a\x45\xdf\xa3"):
        return None if writes == "video" and replace_own else "a video"
    if b"\0" not in head and head.decode("utf-8", errors="replace").count("\ufffd") <= 1:
        return "a text file"
    return "a binary file"


_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: the sizes of a BMP's info header (BITMAPCOREHEADER .. BITMAPV5HEADER)
_BMP_INFO_SIZES = (12, 16, 40, 52, 56, 64, 108, 124)
#: how far into a PNG or JPEG the mark is looked for (it is written before the pixels)
_MARK_SEARCH_BYTES = 1 << 16


def _image_format(head: bytes) -> str | None:
    """"png", "jpeg", "bmp" or "tiff" from a file's first bytes; None for anything else."""
    if head.startswith(_PNG_MAGIC):
        return "png"
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if head[:2] == b"BM" and len(head) >= 18 and int.from_bytes(head[14:18], "little") in _BMP_INFO_SIZES:
        return "bmp"
    if head[:4] in (b"II*\0", b"MM\0*"):
        return "tiff"
    return None


def _bmp_tag(mark: str) -> bytes:
    return zlib.crc32(mark.encode()).to_bytes(4, "little")


def mark_image(data: bytes, mark: str, note: str = "") -> bytes:
    """An encoded image (``data``: a PNG, JPEG, BMP or TIFF as OpenCV encodes it) that carries
    ``mark`` (ASCII) where its format keeps a writer's text and image readers skip it: a PNG
    ``tEXt`` chunk (keyword Software; ``note`` in a second one, keyword Description), a JPEG
    comment segment, a TIFF ImageDescription tag (a new first directory at the end of the
    file), or a BMP's two reserved header fields (4 bytes: a CRC-32 of ``mark``; no
    ``note``). The pixels are untouched. Other data, a BigTIFF and a TIFF that would pass
    4 GiB are returned as they are. :func:`image_marked` reads the mark back."""
    text = f"{mark}: {note}" if note else mark
    fmt = _image_format(data[:32])
    if fmt == "png" and data[12:16] == b"IHDR":
        end = 8 + 12 + int.from_bytes(data[8:12], "big")  # after IHDR, which must come first

        def chunk(keyword: str, value: str) -> bytes:
            body = keyword.encode("latin-1") + b"\0" + value.encode("latin-1", errors="replace")
            return struct.pack(">I", len(body)) + b"tEXt" + body + struct.pack(">I", zlib.crc32(b"tEXt" + body))

        extra = chunk("Software", mark) + (chunk("Description", note) if note else b"")
        return data[:end] + extra + data[end:]
    if fmt == "jpeg":
        at = 2  # after SOI, and after the JFIF APP0 segment that must follow it
        if data[2:4] == b"\xff\xe0":
            at = 4 + int.from_bytes(data[4:6], "big")
        body = text.encode("latin-1", errors="replace")[:65533]
        return data[:at] + b"\xff\xfe" + struct.pack(">H", len(body) + 2) + body + data[at:]
    if fmt == "bmp":
        return data[:6] + _bmp_tag(mark) + data[10:]
    if fmt == "tiff":
        return _tiff_described(data, text.encode("latin-1", errors="replace"))
    return data


def write_marked_image(path: str | Path, img, mark: str, note: str = "") -> Path:
    """Encode ``img`` (OpenCV's BGR or grey array) in ``path``'s format, :func:`mark_image` it
    with ``mark`` (and ``note``), and put it at ``path`` atomically (:func:`replace_atomically`).
    Raises ValueError when OpenCV cannot encode that format, OSError when it cannot be written."""
    import cv2

    path = Path(path)
    try:
        ok, buf = cv2.imencode(path.suffix.lower(), img)
    except cv2.error:  # (a suffix no encoder has: OpenCV raises, it does not return False)
        ok = False
    if not ok:
        raise ValueError(f"cannot encode an image as {path.suffix or 'suffix-less'} for {path}")
    data = mark_image(buf.tobytes(), mark, note)
    return replace_atomically(path, lambda tmp: tmp.write_bytes(data))


def _tiff_described(data: bytes, text: bytes) -> bytes:
    """``data`` (a classic TIFF) with its first directory copied to the end with an
    ImageDescription tag (270) of ``text`` and the header pointing to the copy; the old
    directory stays, unreferenced (every offset in it is absolute: the pixels stay where
    they are)."""
    bo = "<" if data[:2] == b"II" else ">"
    (version, first) = struct.unpack(bo + "HI", data[2:8])
    if version != 42 or first + 2 > len(data):
        return data
    n = struct.unpack(bo + "H", data[first:first + 2])[0]
    entries = [data[first + 2 + 12 * i:first + 14 + 12 * i] for i in range(n)]
    next_ifd = data[first + 2 + 12 * n:first + 6 + 12 * n]
    out = bytearray(data)
    value = text + b"\0"
    if len(value) <= 4:  # a value of 4 bytes or less is held in the entry itself, not at an offset
        entry = struct.pack(bo + "HHI", 270, 2, len(value)) + value.ljust(4, b"\0")
    else:
        out += b"\0" * (len(out) % 2)  # (offsets are word aligned)
        entry = struct.pack(bo + "HHII", 270, 2, len(value), len(out))
        out += value + b"\0" * (len(value) % 2)

    def tag(entry: bytes) -> int:
        return struct.unpack(bo + "H", entry[:2])[0]

    entries = sorted([e for e in entries if tag(e) != 270] + [entry], key=tag)  # (entries ascend by tag)
    out += b"\0" * (len(out) % 2)
    ifd = len(out)
    out += struct.pack(bo + "H", len(entries)) + b"".join(entries) + next_ifd
    if len(out) >= 1 << 32:
        return data
    out[4:8] = struct.pack(bo + "I", ifd)
    return bytes(out)


def image_marked(path: str | Path, mark: str) -> bool:
    """Whether the image at ``path`` carries ``mark`` as :func:`mark_image` writes it (a
    file that cannot be read does not)."""
    want = mark.encode("latin-1")
    try:
        with open(Path(path).expanduser(), "rb") as f:
            head = f.read(_MARK_SEARCH_BYTES)
            fmt = _image_format(head)
            if fmt == "tiff":
                text = _tiff_description(f, head)
                return text == want or text.startswith(want + b": ")
    except OSError:
        return False
    if fmt == "bmp":
        return head[6:10] == _bmp_tag(mark)
    if fmt == "png":
        i = 8
        while i + 8 <= len(head):
            n, kind = int.from_bytes(head[i:i + 4], "big"), head[i + 4:i + 8]
            if kind in (b"IDAT", b"IEND"):
                break
            if kind == b"tEXt":
                keyword, _, text = head[i + 8:i + 8 + n].partition(b"\0")
                if keyword == b"Software" and text == want:
                    return True
            i += 12 + n
        return False
    if fmt == "jpeg":
        i = 2
        while i + 4 <= len(head) and head[i] == 0xFF and head[i + 1] not in (0xD9, 0xDA):  # to EOI or SOS
            n = int.from_bytes(head[i + 2:i + 4], "big")
            if head[i + 1] == 0xFE:
                text = head[i + 4:i + 2 + n]
                if text == want or text.startswith(want + b": "):
                    return True
            i += 2 + n
        return False
    return False


def _tiff_description(f, head: bytes) -> bytes:
    """The ImageDescription (tag 270) of a classic TIFF's first directory; b"" without one."""
    bo = "<" if head[:2] == b"II" else ">"
    version, first = struct.unpack(bo + "HI", head[2:8])
    if version != 42:
        return b""
    f.seek(first)
    raw = f.read(2)
    if len(raw) < 2:
        return b""
    n = struct.unpack(bo + "H", raw)[0]
    table = f.read(12 * n)
    for i in range(len(table) // 12):
        tag, kind, count, value = struct.unpack(bo + "HHII", table[12 * i:12 * i + 12])
        if tag == 270 and kind == 2:
            if count <= 4:
                return table[12 * i + 8:12 * i + 8 + count].rstrip(b"\0")
            f.seek(value)
            return f.read(min(count, 4096)).rstrip(b"\0")
    return b""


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


def save_npz_deterministic(path: str | Path, arrays: dict, comment: bytes = b"") -> Path:
    """An .npz numpy can load, byte-identical for identical arrays (fixed zip
    dates, sorted members, stored uncompressed, no pickles). ``comment``: the zip's comment,
    which numpy does not read (a writer's mark: ``mocapd demo``'s poses carry one)."""
    path = Path(path)

    def write(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
            z.comment = comment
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
