"""Every user-facing string of the editor, by key, in English and Spanish.

The catalogues are flat JSON objects in ``resources/locale/<lang>.json`` mapping a dotted key
(``"panel.train.title"``) to a text with ``str.format`` named placeholders (``"{done} of
{total}"``). The key set is the same in every language and placeholders match key by key (tests
check both, and that every ``tr("...")`` literal in editor/ names a key that exists), so a
translation can never crash a format call or show a raw key.

Look-ups never raise in front of the user: a key missing from a catalogue falls back to English,
and a key missing from English (a bug the tests exist to catch) shows the key itself. Hand-written
rather than gettext because the catalogues must be plain JSON a translator edits without tools,
checkable by a ten-line test; there are no plurals beyond what a placeholder can carry.

Thread affinity: a Translator is immutable after construction; any thread may call it.
"""

from __future__ import annotations

import json
import string
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from cloudstudio.io.errors import InputError

LANGUAGES = ("en", "es")
DEFAULT_LANGUAGE = "en"
LOCALE_DIR = Path(__file__).resolve().parent.parent / "resources" / "locale"


def placeholders(text: str) -> frozenset[str]:
    """Named fields of a format string: ``"{a} of {b:.1f}"`` -> {"a", "b"}."""
    return frozenset(name for _, name, _, _ in string.Formatter().parse(text) if name)


def catalogue_path(language: str, locale_dir: Path = LOCALE_DIR) -> Path:
    return locale_dir / f"{language}.json"


def load_catalogue(language: str, locale_dir: Path = LOCALE_DIR) -> dict[str, str]:
    """The key -> text map of `language`; InputError for an unknown language or a bad file."""
    if language not in LANGUAGES:
        raise InputError(f"Unknown interface language '{language}'.",
                         f"Choose one of: {', '.join(LANGUAGES)}.")
    path = catalogue_path(language, locale_dir)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"The translation file '{path}' cannot be read ({exc}).",
                         "Reinstall cloudstudio to restore its resources.") from exc
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                             for k, v in data.items()):
        raise InputError(f"The translation file '{path}' is not a flat map of texts.",
                         "Reinstall cloudstudio to restore its resources.")
    return data


@dataclass(frozen=True)
class Translator:
    """``tr(key, **params)`` in one language, falling back to English, then to the key."""

    language: str
    texts: Mapping[str, str]
    fallback: Mapping[str, str] = field(default_factory=dict)

    def __call__(self, key: str, **params: Any) -> str:
        text = self.texts.get(key) or self.fallback.get(key)
        if text is None:
            return key
        try:
            return text.format(**params)
        except (KeyError, IndexError, ValueError):
            # A caller passed too few parameters: show the unformatted text rather than crash
            # a dialog that is probably reporting another error already.
            return text

    def has(self, key: str) -> bool:
        return key in self.texts


@cache
def translator(language: str = DEFAULT_LANGUAGE) -> Translator:
    """The shared Translator of `language` (catalogues are read once per process)."""
    texts = load_catalogue(language)
    fallback = texts if language == DEFAULT_LANGUAGE else load_catalogue(DEFAULT_LANGUAGE)
    return Translator(language, texts, fallback)


def tr(key: str, language: str = DEFAULT_LANGUAGE, **params: Any) -> str:
    """Shorthand for ``translator(language)(key, **params)``."""
    return translator(language)(key, **params)
