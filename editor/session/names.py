"""Display names in a session: labels for people, never identities (pure functions, no I/O).

A viewer is identified by the random client id its Hello carries (codec.Hello.client_id), which
only the host sees; the name it asks for is only a label. The host cleans that label
(`clean_name`) and makes it unique in the session (`unique_name`: "Ana", "Ana (2)", ...), so two
viewers who both kept the default name, or one who copies another's, get distinct labels and
neither can take the other's place or control.

Cleaning, in order: Unicode NFKC (full-width and compatibility forms fold to their plain letters,
so "Ａｎａ" is "Ana"); every control, format (bidi overrides and isolates, zero-width spaces and
joiners), surrogate, private-use and unassigned character is dropped; any run of separators
becomes one space, trimmed at both ends; more than MAX_MARKS combining marks on one letter are
dropped (no "Zalgo" text spilling over the UI); the result is cut to MAX_NAME_CHARS characters.
A name with nothing left becomes the fallback. Uniqueness compares case-folded names.
"""

from __future__ import annotations

import unicodedata
from typing import Iterable

MAX_NAME_CHARS = 32
MAX_NAME_BYTES = 64  # codec.PEER_NAME's cap: the cleaned name plus any " (n)" suffix fits it
MAX_MARKS = 2
_DROPPED = {"Cc", "Cf", "Cs", "Co", "Cn"}


def clean_name(raw: str, fallback: str = "viewer") -> str:
    """The label shown for `raw` (see module doc); never empty, at most MAX_NAME_CHARS."""
    text = unicodedata.normalize("NFKC", raw if isinstance(raw, str) else "")
    out: list[str] = []
    marks = 0
    for ch in text:
        cat = unicodedata.category(ch)
        if cat in _DROPPED:
            continue
        if cat[0] == "Z" or ch.isspace():
            if out and out[-1] != " ":
                out.append(" ")
            marks = 0
            continue
        if cat[0] == "M":
            if not out or out[-1] == " " or marks >= MAX_MARKS:
                continue
            marks += 1
        else:
            marks = 0
        out.append(ch)
    name = "".join(out).strip()[:MAX_NAME_CHARS].rstrip()
    return _fit_bytes(name, MAX_NAME_BYTES) if name else fallback


def unique_name(name: str, taken: Iterable[str]) -> str:
    """`name`, or `name (2)`, `name (3)`, ... : the first not in `taken` (case-folded)."""
    used = {t.casefold() for t in taken if t}
    if name.casefold() not in used:
        return name
    n = 2
    while True:
        suffix = f" ({n})"
        candidate = _fit_bytes(name, MAX_NAME_BYTES - len(suffix.encode("utf-8"))) + suffix
        if candidate.casefold() not in used:
            return candidate
        n += 1


def _fit_bytes(text: str, cap: int) -> str:
    """`text` cut (at a character boundary) to at most `cap` UTF-8 bytes."""
    while len(text.encode("utf-8")) > cap:
        text = text[:-1]
    return text
