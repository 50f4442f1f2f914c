"""Uploaded Autobike files: unpack a zipped LabVIEW run folder safely, and give stored files safe names.

A zip is refused, before anything is written, when any entry is absolute, climbs out with
``..``, uses a backslash or a drive letter, is a link, has a name outside letters, digits,
space and ``._-()`` , nests deeper than one folder, or when there are too many entries or
they unpack to more than ``MAX_UNPACKED_BYTES`` (or compress suspiciously well). Files
are written only into a fresh directory the caller owns.
"""

from __future__ import annotations

import hashlib
import io
import re
import stat
import zipfile
from pathlib import Path, PurePosixPath

from core.autobike.errors import AutobikeFileError

MAX_ENTRIES = 64
MAX_UNPACKED_BYTES = 64 * 1024 * 1024
MAX_RATIO = 200  # uncompressed / compressed of any one entry: beyond this it is a zip bomb
SAFE_PART = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 ._()-]{0,127}$")


def check_zip(data: bytes, source: str = "upload.zip") -> list[zipfile.ZipInfo]:
    """The entries to unpack (files only); raises AutobikeFileError naming every bad entry."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise AutobikeFileError(source, [f"not a zip file: {exc}"]) from None
    problems: list[str] = []
    if len(infos) > MAX_ENTRIES:
        raise AutobikeFileError(source, [f"{len(infos)} entries, more than the {MAX_ENTRIES} allowed"])
    total = 0
    files: list[zipfile.ZipInfo] = []
    for info in infos:
        name = info.filename
        mode = info.external_attr >> 16
        if "\\" in name or name.startswith("/") or re.match(r"^[A-Za-z]:", name):
            problems.append(f"{name!r}: absolute or Windows path")
            continue
        parts = PurePosixPath(name).parts
        if any(p in ("..", ".") for p in name.split("/")):
            problems.append(f"{name!r}: '..' or '.' in the path")
            continue
        if stat.S_ISLNK(mode):
            problems.append(f"{name!r}: a symbolic link")
            continue
        if info.is_dir():
            if len(parts) > 1 or not all(SAFE_PART.match(p) for p in parts):
                problems.append(f"{name!r}: folder name not allowed")
            continue
        if len(parts) > 2:
            problems.append(f"{name!r}: nested deeper than one folder")
            continue
        if not all(SAFE_PART.match(p) for p in parts):
            problems.append(f"{name!r}: name not allowed (letters, digits, space and ._-() only)")
            continue
        if info.flag_bits & 0x1:
            problems.append(f"{name!r}: encrypted")
            continue
        total += info.file_size
        if info.compress_size and info.file_size / info.compress_size > MAX_RATIO:
            problems.append(f"{name!r}: compresses {info.file_size // info.compress_size}:1, refused")
            continue
        files.append(info)
    if total > MAX_UNPACKED_BYTES:
        problems.append(f"unpacks to {total} bytes, more than the {MAX_UNPACKED_BYTES} allowed")
    if problems:
        raise AutobikeFileError(source, problems)
    if not files:
        raise AutobikeFileError(source, ["the zip holds no files"])
    return files


def unpack_zip(data: bytes, dest: Path, source: str = "upload.zip") -> Path:
    """Unpack a checked zip into the empty directory ``dest``; the run folder (``dest`` or its one folder)."""
    files = check_zip(data, source)
    dest.mkdir(parents=True, exist_ok=True)
    if any(dest.iterdir()):
        raise ValueError(f"{dest} is not empty")
    zf = zipfile.ZipFile(io.BytesIO(data))
    written = 0
    for info in files:
        target = dest.joinpath(*PurePosixPath(info.filename).parts)
        if not target.resolve().is_relative_to(dest.resolve()):
            raise AutobikeFileError(source, [f"{info.filename!r}: outside the folder"])
        target.parent.mkdir(parents=True, exist_ok=True)
        with zf.open(info) as src, target.open("xb") as out:
            while chunk := src.read(1 << 20):
                written += len(chunk)
                if written > MAX_UNPACKED_BYTES:
                    raise AutobikeFileError(source, ["unpacks to more than it declares"])
                out.write(chunk)
    subdirs = [p for p in dest.iterdir() if p.is_dir()]
    top_files = [p for p in dest.iterdir() if p.is_file()]
    return subdirs[0] if len(subdirs) == 1 and not top_files else dest


def content_id(data: bytes) -> str:
    """A short name-safe id of the content (sha256, 16 hex digits)."""
    return hashlib.sha256(data).hexdigest()[:16]


def safe_stem(name: str, default: str = "upload") -> str:
    """A file name stem of letters, digits, '-' and '_' only (at most 48 characters)."""
    stem = re.sub(r"[^A-Za-z0-9_-]+", "-", PurePosixPath(name.replace("\\", "/")).stem).strip("-_")
    return (stem or default)[:48]
