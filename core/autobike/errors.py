"""The one error the Autobike file readers raise: a file that cannot be used, with where and why."""

from __future__ import annotations

from pathlib import Path


class AutobikeFileError(ValueError):
    """A file that cannot be used; ``problems`` holds one readable line each (row or field named)."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        shown = "; ".join(problems[:5]) + (f"; and {len(problems) - 5} more" if len(problems) > 5 else "")
        super().__init__(f"{source}: {shown}")


def read_bounded(path: Path, max_bytes: int) -> bytes:
    """A file's bytes, refused (AutobikeFileError) when larger than ``max_bytes`` or unreadable."""
    try:
        size = path.stat().st_size
        if size > max_bytes:
            raise AutobikeFileError(str(path), [f"file is {size} bytes, more than the {max_bytes} allowed"])
        return path.read_bytes()
    except OSError as exc:
        raise AutobikeFileError(str(path), [f"cannot read: {exc.strerror}"]) from None


def decode_text(data: bytes, source: str, max_bytes: int) -> str:
    """UTF-8 (or Latin-1) text of a file's bytes; refuses binary and oversized input."""
    if len(data) > max_bytes:
        raise AutobikeFileError(source, [f"file is {len(data)} bytes, more than the {max_bytes} allowed"])
    if b"\x00" in data[:65536]:
        raise AutobikeFileError(source, ["not a text file (it holds NUL bytes)"])
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
        printable = sum(ch.isprintable() or ch in "\r\n\t" for ch in text[:65536])
        if printable < 0.95 * min(len(text), 65536):
            raise AutobikeFileError(source, ["not a text file"]) from None
        return text
