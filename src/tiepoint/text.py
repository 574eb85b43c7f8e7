"""Text that is safe to print on one line: file names come from the file
system, and a name may hold a newline, a terminal escape sequence or bytes
that are not UTF-8."""

from __future__ import annotations

import re

# C0 and C1 controls, DEL, the line and paragraph separators, the bidirectional
# overrides and isolates (which reorder what a terminal shows), lone surrogates
# (undecodable bytes of a file name)
_UNPRINTABLE = re.compile("[\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u2028-\u202e\u2066-\u2069\ud800-\udfff]")
_SHORT = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


def _escape(m: re.Match) -> str:
    c = m.group()
    if c in _SHORT:
        return _SHORT[c]
    n = ord(c)
    return f"\\x{n:02x}" if n < 0x100 else f"\\u{n:04x}"


def printable(text: object) -> str:
    """``text`` with every control character written as an escape (``\\n``,
    ``\\x1b``, ``\\u202e``), so it prints as one line and cannot steer the
    terminal; other text, backslashes included, is unchanged."""
    return _UNPRINTABLE.sub(_escape, str(text))


def duration(seconds: float) -> str:
    """A time, as a progress line says it: seconds below a minute and a
    half, minutes below an hour and a half, then hours."""
    if seconds >= 5400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 60:.0f} min" if seconds >= 90 else f"{seconds:.0f} s"
