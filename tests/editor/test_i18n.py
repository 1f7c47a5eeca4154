"""Locale catalogues: same keys, no empty texts, matching placeholders, every used key exists."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from cloudstudio.editor import i18n
from cloudstudio.io.errors import InputError

ROOT = Path(__file__).resolve().parents[2]
EDITOR = ROOT / "editor"


def catalogues() -> dict[str, dict[str, str]]:
    return {lang: i18n.load_catalogue(lang) for lang in i18n.LANGUAGES}


def test_catalogues_have_exactly_the_same_keys() -> None:
    cats = catalogues()
    keys = {lang: set(c) for lang, c in cats.items()}
    en = keys["en"]
    for lang, k in keys.items():
        assert k == en, f"{lang}: missing {sorted(en - k)}, extra {sorted(k - en)}"
    assert len(en) >= 100                # the editor's whole vocabulary, not a stub


def test_no_empty_values_and_no_duplicate_keys() -> None:
    for lang in i18n.LANGUAGES:
        path = i18n.catalogue_path(lang)
        pairs = json.loads(path.read_text(encoding="utf-8"), object_pairs_hook=lambda p: p)
        names = [k for k, _ in pairs]
        assert len(names) == len(set(names)), f"{path}: duplicate keys"
        empty = [k for k, v in pairs if not v.strip()]
        assert not empty, f"{path}: empty texts for {empty}"


def test_placeholders_match_key_by_key() -> None:
    cats = catalogues()
    bad = [(k, lang) for lang in i18n.LANGUAGES for k, text in cats[lang].items()
           if i18n.placeholders(text) != i18n.placeholders(cats["en"][k])]
    assert not bad, f"placeholders differ: {bad}"
    # The check itself sees a difference (it must be able to fail):
    assert i18n.placeholders("{done} of {total:.0f}") == {"done", "total"}
    assert i18n.placeholders("{done} de {totl}") != i18n.placeholders("{done} of {total}")


def test_spanish_is_translated_not_copied() -> None:
    cats = catalogues()
    # Texts that may legitimately be equal (names, units, pure placeholders) stay few.
    same = [k for k, v in cats["es"].items() if v == cats["en"][k]]
    assert len(same) <= 12, same


def _used_keys() -> set[tuple[str, str]]:
    """Literal first arguments of tr(...) / self.tr(...) / i18n.tr(...) calls in editor/."""
    used = set()
    for path in EDITOR.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                    and isinstance(node.args[0].value, str):
                name = getattr(node.func, "id", None) or getattr(node.func, "attr", None)
                if name in ("tr", "_tr"):
                    used.add((str(path.relative_to(ROOT)), node.args[0].value))
    return used


def test_every_key_used_in_editor_code_exists() -> None:
    en = i18n.load_catalogue("en")
    used = _used_keys()
    assert any(key == "job.error.internal" for _, key in used)   # the scan finds real calls
    missing = sorted(f"{where}: {key}" for where, key in used if key not in en)
    assert not missing, missing


def test_translate_with_params_and_fallbacks() -> None:
    es = i18n.translator("es")
    assert es("job.progress", done=3, total=10) == "3 de 10"
    assert es("panel.train.psnr", psnr=27.456) == "PSNR 27.5 dB"
    assert i18n.tr("job.eta", "en", eta="2 min") == "about 2 min left"
    # Missing from Spanish -> English; missing everywhere -> the key; missing params -> raw text.
    partial = i18n.Translator("es", {"a": "uno"}, {"a": "one", "b": "two"})
    assert (partial("a"), partial("b"), partial("c")) == ("uno", "two", "c")
    assert es("job.progress") == "{done} de {total}"
    assert i18n.translator("es") is es   # read once per process


def test_unknown_language_and_broken_file(tmp_path) -> None:
    with pytest.raises(InputError, match="Unknown interface language 'fr'"):
        i18n.load_catalogue("fr")
    (tmp_path / "en.json").write_text('{"a": 1}', encoding="utf-8")
    with pytest.raises(InputError, match="not a flat map"):
        i18n.load_catalogue("en", tmp_path)
    (tmp_path / "es.json").write_text("{", encoding="utf-8")
    with pytest.raises(InputError, match="cannot be read"):
        i18n.load_catalogue("es", tmp_path)
