"""PCD (Point Cloud Library) files: ASCII and binary, any fields, padding fields ('_'),
COUNT > 1; decoded with one numpy dtype, returned as fgnss's float32 cloud columns."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fgnss.errors import InputError
from fgnss.io.rosbag import CLOUD_FIELDS

_TYPES = {
    ("F", 4): "f4",
    ("F", 8): "f8",
    ("U", 1): "u1",
    ("U", 2): "u2",
    ("U", 4): "u4",
    ("I", 1): "i1",
    ("I", 2): "i2",
    ("I", 4): "i4",
    ("U", 8): "u8",
    ("I", 8): "i8",
}


def read_pcd(path: str | Path, fields: tuple[str, ...] = CLOUD_FIELDS) -> npt.NDArray[Any]:
    """Points of a PCD file as a structured array with `fields` (float32; ring uint16; 0 when
    the file lacks a field). NaN points are kept (the detector drops them)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise InputError(p, f"cannot read: {err.strerror}") from err
    header: dict[str, list[str]] = {}
    pos = 0
    line_no = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise InputError(p, "no DATA line: not a PCD file?", line_no)
        line = raw[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        line_no += 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        names = header["FIELDS"]
        sizes = [int(x) for x in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(x) for x in header.get("COUNT", ["1"] * len(names))]
        n = int(header.get("POINTS", [0])[0]) or int(header["WIDTH"][0]) * int(
            header.get("HEIGHT", ["1"])[0]
        )
        dims = [int(header[k][0]) for k in ("WIDTH", "HEIGHT", "POINTS") if k in header]
    except (KeyError, ValueError, IndexError) as err:
        raise InputError(p, f"incomplete PCD header ({err})", line_no) from err
    if any(d < 0 for d in dims) or n < 0 or any(c < 1 for c in counts) or any(z < 1 for z in sizes):
        raise InputError(
            p, "negative or zero WIDTH, HEIGHT, POINTS, SIZE or COUNT in the header", line_no
        )
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise InputError(p, "FIELDS, SIZE, TYPE and COUNT have different lengths", line_no)
    fmt = []
    for k, (name, size, typ, cnt) in enumerate(zip(names, sizes, types, counts, strict=True)):
        code = _TYPES.get((typ, size))
        if code is None:
            raise InputError(p, f"field {name!r}: unsupported TYPE {typ} SIZE {size}", line_no)
        nm = name if name != "_" else f"_pad{k}"
        fmt.append((nm, "<" + code, (cnt,)) if cnt > 1 else (nm, "<" + code))
    dt = np.dtype(fmt)
    mode = header["DATA"][0].lower()
    if mode == "binary":
        need = n * dt.itemsize
        if len(raw) - pos < need:
            raise InputError(
                p, f"binary data holds {(len(raw) - pos) // dt.itemsize} of {n} points (truncated)"
            )
        arr = np.frombuffer(raw, dtype=dt, count=n, offset=pos)
    elif mode == "ascii":
        text = raw[pos:].decode("ascii", "replace")
        cols = sum(counts)
        try:
            flat = np.array(re.split(r"\s+", text.strip()), dtype=np.float64)
        except ValueError as err:
            raise InputError(p, f"non-numeric value in ASCII data: {err}") from err
        if flat.size < n * cols:
            raise InputError(p, f"ASCII data holds {flat.size // cols} of {n} points (truncated)")
        mat = flat[: n * cols].reshape(n, cols)
        arr = np.zeros(n, dtype=dt)
        c = 0
        for (nm, *_), cnt in zip(fmt, counts, strict=True):
            arr[nm] = mat[:, c] if cnt == 1 else mat[:, c : c + cnt]
            c += cnt
    else:
        raise InputError(p, f"DATA {mode} is not supported (ascii, binary)", line_no)
    out_dt = np.dtype([(f, "<u2" if f == "ring" else "<f4") for f in fields])
    out = np.zeros(n, dtype=out_dt)
    for f in fields:
        if f in names:
            out[f] = arr[f]
    return out


_STAMP = re.compile(r"(\d{9,10})[._](\d{1,9})|(\d{16,19})")


def pcd_stamp_ns(path: Path) -> int:
    """UTC stamp (ns) from a file name: `1556426874.123456.pcd`, `1556426874_123456789.pcd` or
    `1556426874123456789.pcd`."""
    m = _STAMP.search(path.stem)
    if m is None:
        raise InputError(
            path, "no timestamp in the file name (expected e.g. 1556426874.123456.pcd)"
        )
    if m.group(3):
        return int(m.group(3).ljust(19, "0")[:19])
    return int(m.group(1)) * 1_000_000_000 + int(m.group(2).ljust(9, "0")[:9])


def iter_pcd_folder(folder: str | Path) -> Iterator[tuple[int, Path]]:
    """(UTC stamp ns, path) of every PCD file of a folder, in time order (files read lazily)."""
    d = Path(folder)
    if not d.is_dir():
        raise InputError(d, "PCD folder not found")
    files = sorted(((pcd_stamp_ns(f), f) for f in d.glob("*.pcd")), key=lambda x: x[0])
    if not files:
        raise InputError(d, "no .pcd files in the folder")
    yield from files


def write_ply(path: Path, xyz_m: npt.NDArray[Any], comment: str = "") -> None:
    """A binary little-endian PLY of float32 x, y, z (open3d, CloudCompare and MeshLab read
    it), written atomically and noted in the run folder."""
    from fgnss.io.results import atomic_write_bytes

    pts = np.ascontiguousarray(np.asarray(xyz_m, dtype="<f4").reshape(-1, 3))
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {c}" for c in comment.splitlines() if c]
    head += [f"element vertex {len(pts)}", "property float x", "property float y",
             "property float z", "end_header"]  # fmt: skip
    with atomic_write_bytes(path) as f:
        f.write(("\n".join(head) + "\n").encode("ascii"))
        f.write(pts.tobytes())
