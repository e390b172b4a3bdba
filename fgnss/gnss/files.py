"""What an input file is, by its first bytes (never by its name), and its RINEX text with any
compression undone: gzip (.gz), Unix compress (.Z), bzip2, zip and Hatanaka (.crx, .##d),
the last two through the `hatanaka` package."""

from __future__ import annotations

import bz2
import io
import zipfile
import zlib
from pathlib import Path
from typing import Any

from fgnss.errors import InputError, RinexError

HEAD_BYTES = 65536
COMPRESSED = {
    b"\x1f\x8b": "gzip",
    b"\x1f\x9d": "compress",  # Unix compress (.Z)
    b"BZh": "bzip2",
    b"PK\x03\x04": "zip",
}
DESCRIPTION = {
    "missing": "no such file",
    "folder": "a folder, not a file",
    "empty": "file is empty",
    "zeros": "all zero bytes (a file never written?)",
    "gzip": "gzip-compressed",
    "compress": "Unix-compress (.Z) compressed",
    "bzip2": "bzip2-compressed",
    "zip": "a zip archive",
    "hatanaka": "Hatanaka-compressed RINEX (CRX)",
    "rinex_obs": "RINEX observations",
    "rinex_nav": "RINEX navigation data",
    "rinex": "a RINEX file",
    "ubx": "a u-blox UBX log",
    "nmea": "an NMEA log (positions only, no raw measurements)",
    "text": "a text file",
    "binary": "a binary file",
}


def sniff(path: Path) -> str:
    """The kind of the file at `path` (a key of DESCRIPTION)."""
    if not path.exists():
        return "missing"
    if path.is_dir():
        return "folder"
    try:
        with path.open("rb") as f:
            head = f.read(HEAD_BYTES)
    except OSError as err:
        raise InputError(path, f"cannot read: {err.strerror}") from err
    return sniff_bytes(head)


def sniff_bytes(head: bytes) -> str:
    """The kind of a file from its first bytes."""
    if not head or not head.strip(b" \t\r\n"):
        return "empty"
    if not head.strip(b"\x00"):
        return "zeros"
    for magic, kind in COMPRESSED.items():
        if head.startswith(magic):
            return kind
    first = head.split(b"\n", 1)[0]
    if b"COMPACT RINEX" in first[:80] or b"CRINEX VERS" in first:
        return "hatanaka"
    if b"RINEX VERSION" in first[60:]:
        t = first[20:21]
        return "rinex_obs" if t == b"O" else "rinex_nav" if t in b"NGHBCELJ" else "rinex"
    if b"\xb5\x62" in head:
        return "ubx"
    text = head.replace(b"\r", b"")
    lines = [ln for ln in text.split(b"\n") if ln.strip()]
    if lines and sum(ln.startswith(b"$") for ln in lines) >= 0.8 * len(lines):
        return "nmea"
    bad = sum(1 for b in head if b < 9 or 13 < b < 32)
    return "binary" if bad > len(head) // 100 else "text"


def open_decompressed(path: Path) -> io.BufferedIOBase:
    """The file's bytes with its compression (gzip, bzip2, zip of one file, .Z) undone, as a
    binary stream: gzip and bzip2 are streamed, .Z and zip members are read whole. A file
    that is none of these is opened as it is."""
    kind = sniff(path)
    try:
        if kind in ("gzip", "bzip2"):
            return io.BufferedReader(Inflated(path, kind), 1 << 16)
        if kind == "compress":
            import ncompress  # hatanaka's own dependency

            return io.BytesIO(ncompress.decompress(path.read_bytes()))
        if kind == "zip":
            with zipfile.ZipFile(path) as zf:
                names = [n for n in zf.namelist() if not n.endswith("/")]
                if len(names) != 1:
                    raise InputError(path, f"a zip archive of {len(names)} files; give one file")
                return io.BytesIO(zf.read(names[0]))
        return path.open("rb")
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as err:
        raise InputError(path, f"{DESCRIPTION[kind]}, but it does not decompress: {err}") from err


class Inflated(io.RawIOBase):
    """A gzip (one member or several) or bzip2 file's content as a raw stream. A file cut
    short (a copy interrupted) or damaged ends where its good data does: every byte before
    the damage is delivered, and `cut_short` says why it ended early."""

    def __init__(self, path: Path, kind: str) -> None:
        self._f = path.open("rb")
        self._gzip = kind == "gzip"
        self._d = self._decoder()
        self._out = memoryview(b"")
        self._in = 0  # compressed bytes read
        self.cut_short = ""

    def _decoder(self) -> Any:
        return zlib.decompressobj(wbits=31) if self._gzip else bz2.BZ2Decompressor()

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        while not self._out:
            if self.cut_short:
                return 0
            raw = self._f.read(1 << 16)
            if not raw:
                if not self._d.eof:
                    self.cut_short = f"the compressed data stops after {self._in} bytes"
                return 0
            self._in += len(raw)
            self._out = memoryview(self._inflate(raw))
        n = min(len(b), len(self._out))
        b[:n] = self._out[:n]
        self._out = self._out[n:]
        return n

    def _inflate(self, raw: bytes) -> bytes:
        out: list[bytes] = []
        while raw:
            if self._d.eof:  # the next member of a multi-member gzip (or trailing bytes)
                if not raw.strip(b"\x00"):
                    return b"".join(out)  # zero padding after the last member
                self._d = self._decoder()
            try:
                out.append(self._d.decompress(raw))
            except (zlib.error, OSError, EOFError) as err:
                self.cut_short = f"damaged compressed data near byte {self._in}: {err}"
                break
            raw = self._d.unused_data if self._d.eof else b""
        return b"".join(out)

    def close(self) -> None:
        self._f.close()
        super().close()


def cut_short(f: io.BufferedIOBase) -> str:
    """Why a stream of `open_decompressed` ended before its file's data did ("" if not)."""
    return str(getattr(getattr(f, "raw", None), "cut_short", ""))


def content_kind(path: Path) -> str:
    """`sniff` of what a compressed file holds (a gzip'd UBX log: `ubx`; a gzip'd CRX:
    `hatanaka`); the kind of any other file, or of one whose head does not decompress."""
    kind = sniff(path)
    if kind not in COMPRESSED.values():
        return kind
    try:
        with open_decompressed(path) as f:
            head = f.read(HEAD_BYTES)
    except (InputError, OSError, EOFError, ValueError):
        return kind  # read again by the reader, which names the damage
    return sniff_bytes(head) if head else kind


def describe(path: Path) -> str:
    return DESCRIPTION[sniff(path)]


def rinex_bytes(path: Path) -> bytes:
    """The plain RINEX bytes of `path`, decompressed (gzip, .Z, bzip2, zip, Hatanaka) as
    needed; a file that is none of these is returned as it is."""
    kind = sniff(path)
    if kind in ("missing", "folder", "empty", "zeros"):
        raise InputError(path, DESCRIPTION[kind])
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read file: {err.strerror}") from err
    if kind not in COMPRESSED.values() and kind != "hatanaka":
        return data
    import hatanaka

    try:
        out = hatanaka.decompress(data)
    except Exception as err:  # the package raises ValueError, HatanakaException, OSError ...
        raise InputError(path, f"{DESCRIPTION[kind]}, but it does not decompress: {err}") from err
    inner = sniff_bytes(out[:HEAD_BYTES])
    if inner == "hatanaka":  # e.g. a gzip of a CRX the first pass only unzipped
        try:
            out = hatanaka.decompress(out)
        except Exception as err:
            raise InputError(path, f"Hatanaka decompression failed: {err}") from err
    return out


def require_text(path: Path, what: str) -> None:
    """Refuse, naming what the file is, anything but a text file (CSV, .pos, YAML)."""
    kind = sniff(path)
    if kind in ("text", "nmea"):
        return
    if kind == "missing":
        raise InputError(path, f"{what} not found")
    raise InputError(path, f"{DESCRIPTION[kind]}, not {what}")


def rinex_lines(path: Path) -> list[str]:
    """The file's lines, decompressed first when it is gzip, .Z, bzip2, zip or Hatanaka."""
    try:
        data = rinex_bytes(path)
    except InputError as err:
        raise RinexError(path, err.message) from err
    text = data.decode("latin-1")
    del data  # a 200 MB file: the bytes go before the lines are made
    if not text or text.isspace():
        raise RinexError(path, "file is empty")
    return text.splitlines()


def rinex_float(s: str) -> float:
    s = s.strip()
    if not s:
        return float("nan")
    return float(s.replace("D", "E").replace("d", "E"))


def rinex_version(path: Path, lines: list[str]) -> tuple[float, str, str]:
    first = lines[0]
    if "RINEX VERSION / TYPE" not in first:
        kind = sniff_bytes("\n".join(lines[:200]).encode("latin-1"))
        what = {"text": "a text file, not RINEX", "rinex": "not a RINEX file fgnss reads"}.get(
            kind, f"it is {DESCRIPTION[kind]}"
        )
        raise RinexError(path, f"first line is not a 'RINEX VERSION / TYPE' record: {what}", 1)
    try:
        version = float(first[:9])
    except ValueError as err:
        raise RinexError(path, f"bad RINEX version {first[:9].strip()!r}", 1) from err
    if not (2.0 <= version < 4.03):
        raise RinexError(
            path, f"RINEX version {version} is not supported (2.10-3.05, 4.00-4.02)", 1
        )
    return version, first[20:21], first[40:41]
