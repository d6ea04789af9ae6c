"""Read back what matplotlib wrote into a PDF: page count and the text of each page.

No PDF library is required. matplotlib writes every page as an uncompressed page object
(``/Type /Page``) and its content as a Flate stream in which text shows as ``(...) Tj`` and
``[(...) kern (...)] TJ``; with ``pdf.fonttype`` 42 each character is two bytes (UTF-16BE
of the glyph's character for the BMP), with Type 3 fonts one byte. pypdf or pdftotext,
when present, give a second opinion in the tests.
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path

_PAGE = re.compile(rb"/Type\s*/Page(?![s\w])")
_STREAM = re.compile(rb"stream\r?\n(.*?)\r?\nendstream", re.S)
_ESCAPES = {ord("n"): b"\n", ord("r"): b"\r", ord("t"): b"\t", ord("b"): b"\b", ord("f"): b"\f",
            ord("("): b"(", ord(")"): b")", ord("\\"): b"\\"}


def page_count(path: Path) -> int:
    """Number of page objects in the PDF."""
    return len(_PAGE.findall(path.read_bytes()))


def _literal_strings(chunk: bytes) -> list[bytes]:
    """The PDF literal strings ``(...)`` in ``chunk``, unescaped, in order."""
    out, i, n = [], 0, len(chunk)
    while i < n:
        if chunk[i] != ord("("):
            i += 1
            continue
        depth, i, buf = 1, i + 1, bytearray()
        while i < n and depth:
            c = chunk[i]
            if c == ord("\\") and i + 1 < n:
                nxt = chunk[i + 1]
                if nxt in _ESCAPES:
                    buf += _ESCAPES[nxt]
                    i += 2
                    continue
                octal = re.match(rb"[0-7]{1,3}", chunk[i + 1:i + 4])
                if octal:
                    buf.append(int(octal.group(), 8) & 0xFF)
                    i += 1 + len(octal.group())
                    continue
                i += 2
                continue
            if c == ord("("):
                depth += 1
            elif c == ord(")"):
                depth -= 1
                if depth == 0:
                    i += 1
                    break
            buf.append(c)
            i += 1
        out.append(bytes(buf))
    return out


def _decode(raw: bytes) -> str:
    if len(raw) % 2 == 0 and raw and all(b == 0 for b in raw[0::2]):
        return raw.decode("utf-16-be", errors="replace")
    return raw.decode("latin-1")


def pdf_text(path: Path) -> str:
    """All text shown in the PDF's content streams, one line per text object."""
    lines = []
    for stream in _STREAM.findall(path.read_bytes()):
        try:
            content = zlib.decompress(stream)
        except zlib.error:
            continue
        # matplotlib writes one BT ... ET text object per text artist
        for block in re.findall(rb"\nBT\n(.*?)\nET\n", content, re.S):
            lines.append("".join(_decode(s) for s in _literal_strings(block)))
    return "\n".join(lines)
