"""Vectorised parsing of RINEX observation fields (F14.3 plus the LLI and strength digits).

A RINEX observation record is a row of 16-character fields: a 14-character number written
F14.3, the loss-of-lock digit, the signal-strength digit. Parsing them one `float()` at a time
costs ~1 us a field, most of the reading time of a long drive. Here every field of a block of
records is parsed at once: the F14.3 ones (spaces, an optional '-', digits, '.', three digits;
nearly all) as integers in numpy, divided by 1000 — which gives the same double as `float()`
(both are the correctly rounded value of an integer below 2**53 over 1000); any other
non-blank field goes through `float()`, and one that is not a number is reported.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FIELD = 16  # characters per observation field
NUMBER = 14  # of which the number
_SP, _MINUS, _DOT, _ZERO = ord(" "), ord("-"), ord("."), ord("0")
# weights of the 13 digit positions of F14.3 (columns 0-9, then 11-13)
_W = 10 ** np.concatenate([np.arange(12, 2, -1), np.arange(2, -1, -1)]).astype(np.int64)
_DIGIT_COLS = np.r_[0:10, 11:14]


def parse_fields(
    records: list[str], n_fields: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int8], list[tuple[int, int, str]]]:
    """Values (n, n_fields; NaN where blank), LLI digits (n, n_fields; 0 where blank or not
    a digit) and the fields that are not numbers as (record, field, text) of `records`,
    each a record's fields from its first one (shorter records are blank at the end)."""
    n = len(records)
    width = FIELD * n_fields
    text = "".join(r[:width].ljust(width) for r in records)
    buf = np.frombuffer(text.encode("ascii", "replace"), dtype=np.uint8)
    chars = buf.reshape(n, n_fields, FIELD)
    num = chars[:, :, :NUMBER]
    space = num == _SP
    blank = space.all(axis=2)
    digit = (num >= _ZERO) & (num <= _ZERO + 9)
    # F14.3: spaces, then an optional '-', then digits up to the '.' in column 10
    head = num[:, :, :10]
    first = np.argmin(space[:, :, :10], axis=2)  # the first non-space (0 when none)
    first = np.where(space[:, :, :10].all(axis=2), 10, first)
    pos = np.arange(10)
    after = pos >= first[..., None]
    sign_at = (pos == first[..., None]) & (head == _MINUS)
    fixed = (
        ~blank
        & (num[:, :, 10] == _DOT)
        & digit[:, :, 11:14].all(axis=2)
        & np.all(~after | digit[:, :, :10] | sign_at, axis=2)
    )
    digits = np.where(digit[:, :, _DIGIT_COLS], num[:, :, _DIGIT_COLS] - _ZERO, 0)
    mantissa = digits.astype(np.int64) @ _W
    sign = np.where(sign_at.any(axis=2), -1.0, 1.0)
    values = np.where(fixed, sign * mantissa / 1000.0, np.nan)
    bad: list[tuple[int, int, str]] = []
    for i, k in zip(*np.nonzero(~blank & ~fixed), strict=True):
        s = records[i][FIELD * k : FIELD * k + NUMBER]
        if s.isspace():  # tabs
            blank[i, k] = True
            continue
        try:
            values[i, k] = float(s)
        except ValueError:
            bad.append((int(i), int(k), s))
    flag = chars[:, :, NUMBER]
    lli = np.where(
        ~blank & (flag >= _ZERO) & (flag <= _ZERO + 9), flag.astype(np.int16) - _ZERO, 0
    ).astype(np.int8)
    return values, lli, bad
