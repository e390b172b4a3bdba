#!/usr/bin/env python3
r"""Are two run folders the same run? For refactors that must not change behaviour: every
file of A is in B and the other way round, each byte-identical once what a run cannot repeat
is masked — the run marker's timestamp, wall-clock times (JSON keys and CSV columns
`latency_ms`, `*time_s`, `elapsed_s`; the report tables' `time (s)` and `(ms)` columns).
Prints each difference (file, line) and exits 1 if there is any.

    tools/reference_runs.sh out/before          # the runs (demo, tst2019, LiDAR detectors, live)
    ... change the code ...
    tools/reference_runs.sh out/after
    python tools/compare_runs.py out/before out/after
    python tools/compare_runs.py --replace /work/base=/work/main before after  # two checkouts
    python tools/compare_runs.py --list out/before out/after     # also the files compared

Figures (PNG, SVG, PDF) are compared as bytes too: matplotlib writes them deterministically
(its SVG date and PDF creation date are masked).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

STAMP = re.compile(rb"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z?")
TIME_KEY = re.compile(r"latency_ms|(^|_)time_s$|elapsed_s$|wall_s$|runtime_s$")
TIME_HEADER = re.compile(r"time \(s\)|\(ms\)")
PDF_DATE = re.compile(rb"/CreationDate \(D:[^)]*\)")
SVG_DATE = re.compile(rb"<dc:date>[^<]*</dc:date>")


def _mask_json(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: ("<time>" if TIME_KEY.search(k) else _mask_json(x)) for k, x in v.items()}
    if isinstance(v, list):
        return [_mask_json(x) for x in v]
    return v


def _mask_tables(text: str) -> str:
    """Markdown and HTML tables: the cells under a header naming a time, masked."""
    out, timed = [], set()
    for line in text.splitlines():
        md = line.startswith("|")
        html = "<tr>" in line
        if md or html:
            cells = (
                re.split(r"\s*\|\s*", line.strip("| "))
                if md
                else re.findall(r"<t[hd][^>]*>(.*?)</t[hd]>", line)
            )
            if any(TIME_HEADER.search(c) for c in cells):
                timed = {i for i, c in enumerate(cells) if TIME_HEADER.search(c)}
            elif timed and cells:
                cells = ["<time>" if i in timed else c for i, c in enumerate(cells)]
                line = "|".join(cells) if md else "".join(f"<td>{c}</td>" for c in cells)
        else:
            timed = set()
        out.append(line)
    return "\n".join(out)


def masked(path: Path) -> bytes:
    """The file's bytes with what a run cannot repeat replaced by a placeholder."""
    data = path.read_bytes()
    if path.suffix == ".json":
        try:
            return json.dumps(_mask_json(json.loads(data)), indent=1, sort_keys=True).encode()
        except ValueError:
            pass
    data = STAMP.sub(b"<stamp>", data)
    if path.suffix == ".pdf":
        return PDF_DATE.sub(b"", data)
    if path.suffix == ".svg":
        return SVG_DATE.sub(b"", data)
    if path.suffix in (".md", ".html"):
        return _mask_tables(data.decode("utf-8", "replace")).encode()
    if path.suffix == ".csv":
        return _mask_csv(data.decode("utf-8", "replace")).encode()
    return data


def _mask_csv(text: str) -> str:
    """A CSV's columns named as times of the run (`latency_ms`), masked."""
    lines = text.splitlines()
    head = next((i for i, ln in enumerate(lines) if ln and not ln.startswith("#")), None)
    if head is None:
        return text
    timed = {i for i, c in enumerate(lines[head].split(",")) if TIME_KEY.search(c.strip())}
    if not timed:
        return text
    for i in range(head + 1, len(lines)):
        cells = lines[i].split(",")
        lines[i] = ",".join("<time>" if j in timed else c for j, c in enumerate(cells))
    return "\n".join(lines)


def differences(a: Path, b: Path, replace: tuple[str, str] | None = None) -> list[str]:
    """What differs between run folders `a` and `b` (empty: the same run); `replace`: a
    path in `a`'s files that is another in `b`'s (two checkouts' dataset caches)."""
    fa = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    fb = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    out = [f"only in {a}: {p}" for p in sorted(fa - fb)]
    out += [f"only in {b}: {p}" for p in sorted(fb - fa)]
    for rel in sorted(fa & fb):
        x, y = masked(a / rel), masked(b / rel)
        if replace is not None:
            x = x.replace(replace[0].encode(), replace[1].encode())
        if x == y:
            continue
        lx, ly = x.split(b"\n"), y.split(b"\n")
        line = next(
            (i for i, (p, q) in enumerate(zip(lx, ly, strict=False)) if p != q),
            min(len(lx), len(ly)),
        )
        show = lx[line][:120] if line < len(lx) else b"<end>"
        out.append(f"{rel}:{line + 1}: differs ({show.decode('utf-8', 'replace')!r} ...)")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--list", action="store_true", help="print the files compared")
    ap.add_argument("--replace", metavar="OLD=NEW", help="a path in A's files that is NEW in B's")
    args = ap.parse_args()
    for d in (args.a, args.b):
        if not d.is_dir():
            print(f"{d}: not a folder", file=sys.stderr)
            return 2
    rep = None
    if args.replace:
        old, _, new = args.replace.partition("=")
        rep = (old, new)
    diff = differences(args.a, args.b, rep)
    if args.list:
        for p in sorted(q.relative_to(args.a) for q in args.a.rglob("*") if q.is_file()):
            print(p)
    for d in diff:
        print(d)
    n = sum(1 for p in args.a.rglob("*") if p.is_file())
    print(f"{n} files in {args.a}: {'the same run' if not diff else f'{len(diff)} differ'}")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
