"""How values are written into the generated files, one rule per target.

Numbers: every float written so that it reads back as the same float64 (``repr``, the
shortest round-trip form) and is typed as a float by YAML 1.1 parsers (ROS 2's, PyYAML) and
C/C++ compilers (always a ``.`` or an exponent with ``.``).

Text: every string that comes from input (a file's path, a robot or joint name, a note that
quotes them) reaches a generated file only through one of the escapers below, each made for
its target, so that no string can end the comment, literal or scalar it is written into:

- :func:`c_comment`: inside a C or C++ comment (``/* ... */`` or ``// ...``);
- :func:`c_string`: a C/C++ string literal, quotes included;
- :func:`yaml_comment`: after ``#`` in YAML;
- :func:`yaml_string`: a YAML double-quoted scalar, quotes included.

Nothing is dropped: what is not plain printable ASCII is written as a backslash escape
(``\\n``, ``\\x00``, ``\\u2028``), so that every escaped comment decodes back to its text
(Python's ``unicode_escape``) and every literal or scalar reads back as it. JSON output
needs no escaper of its own: ``json.dumps`` (ASCII, strict) is one.
"""

from __future__ import annotations

import math


def real(x: float) -> str:
    """``170.59`` -> ``"170.59"``, ``1e-05`` -> ``"1.0e-05"``, ``3`` -> ``"3.0"``
    (PyYAML reads ``1e-05`` as a string: YAML 1.1 floats need the ``.``)."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot export a non-finite number ({x})")
    s = repr(x)
    if "e" in s:
        mantissa, exponent = s.split("e")
        if "." not in mantissa:
            mantissa += ".0"
        s = f"{mantissa}e{exponent}"
    return s  # repr of a finite float always has a "." or an exponent


def reals(xs, sep: str = ", ") -> str:
    return sep.join(real(x) for x in xs)


_NAMED = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


def _code(ch: str) -> str:
    """``ch`` as ``\\xNN``, ``\\uNNNN`` or ``\\UNNNNNNNN`` (the forms C++, YAML and Python
    share)."""
    o = ord(ch)
    if o < 0x100:
        return f"\\x{o:02x}"
    return f"\\u{o:04x}" if o < 0x10000 else f"\\U{o:08x}"


def _plain(ch: str) -> bool:
    return " " <= ch <= "~"  # printable ASCII: no line break, control or unicode separator


def c_comment(text: str) -> str:
    """``text`` for a C or C++ comment: one line of printable ASCII that cannot end or open a
    comment, nor splice the next line into it.

    Escaped (as ``\\n``, ``\\t``, ``\\xNN``, ``\\uNNNN``): line breaks and every other
    character outside printable ASCII; every ``*`` (so no ``*/`` or ``/*`` can form, with
    the caller's text either side too: a ``/`` at either end is escaped as well); every
    ``?`` (no trigraph, ``??/`` being a backslash); a ``\\`` is written ``\\\\``, or
    ``\\x5c`` where only spaces follow it (a backslash before the end of a line splices the
    next line into the comment)."""
    text = str(text)
    last = len(text.rstrip(" "))  # a backslash at or after last - 1 ends the line
    out = []
    for i, ch in enumerate(text):
        if ch == "\\":
            out.append("\\x5c" if i >= last - 1 else "\\\\")
        elif ch in "*?" or (ch == "/" and i in (0, len(text) - 1)):
            out.append(_code(ch))
        elif _plain(ch):
            out.append(ch)
        else:
            out.append(_NAMED.get(ch) or _code(ch))
    return "".join(out)


def c_string(text: str) -> str:
    """``text`` as a C/C++ string literal (quotes included) holding exactly its UTF-8 bytes.

    ``"`` and ``\\`` are escaped, ``?`` as ``\\?`` (no trigraph), and every byte outside
    printable ASCII as a three-digit octal escape (``\\000``, ``\\342``: unlike ``\\x``,
    it cannot swallow a hex digit that follows)."""
    out = ['"']
    for b in str(text).encode("utf-8", "surrogateescape"):
        ch = chr(b)
        if ch in '"\\?':
            out.append("\\" + ch)
        elif _plain(ch):
            out.append(ch)
        else:
            out.append(f"\\{b:03o}")
    out.append('"')
    return "".join(out)


def yaml_comment(text: str) -> str:
    """``text`` for a YAML comment (after ``#``): one line of printable ASCII.

    Line breaks (YAML 1.1 also breaks lines at U+0085, U+2028 and U+2029), control
    characters and all other non-ASCII are written as ``\\n``, ``\\xNN``, ``\\uNNNN``,
    and ``\\`` as ``\\\\`` (so that the comment decodes back to ``text``)."""
    out = []
    for ch in str(text):
        if ch == "\\":
            out.append("\\\\")
        elif _plain(ch):
            out.append(ch)
        else:
            out.append(_NAMED.get(ch) or _code(ch))
    return "".join(out)


def yaml_string(text: str) -> str:
    """``text`` as a YAML double-quoted scalar (quotes included) that any YAML parser reads
    back as exactly ``text``, a string: ``\\`` and ``"`` escaped, everything outside
    printable ASCII as ``\\n``, ``\\t``, ``\\xNN``, ``\\uNNNN`` or ``\\UNNNNNNNN`` (YAML's
    own escapes). Inside double quotes, ``#``, ``: ``, ``---`` and ``...`` are plain text."""
    out = ['"']
    for ch in str(text):
        if ch in '"\\':
            out.append("\\" + ch)
        elif _plain(ch):
            out.append(ch)
        else:
            out.append(_NAMED.get(ch) or _code(ch))
    out.append('"')
    return "".join(out)


def provenance(dep) -> str:
    """One line (raw: escape it for its target): where the numbers come from."""
    sha = f" (sha256 {dep.source_sha256[:16]})" if dep.source_sha256 else ""
    return f"{dep.observer} gains from {dep.source}{sha}, momobs-jax export"
