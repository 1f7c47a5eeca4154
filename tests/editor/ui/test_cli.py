"""`cloudstudio edit` / `bench editor` (bench/cli.py) parsers: arguments, and no heavy import at parse time."""

from __future__ import annotations

import argparse
import subprocess
import sys

from cloudstudio.editor.ui.app import screenshot_script
from cloudstudio.bench.cli import add_editor_parser
from cloudstudio.editor.ui.cli_commands import add_parsers, cmd_edit
from cloudstudio.editor.ui.script import parse_script


def test_edit_arguments() -> None:
    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["edit", "room", "--screenshot", "a.png", "--lang", "es", "--after", "2.5"])
    assert (args.project, args.screenshot, args.lang, args.after, args.func) == ("room", "a.png", "es", 2.5, cmd_edit)
    assert parser.parse_args(["edit"]).project is None


def test_parsers_import_nothing_heavy() -> None:
    code = ("import sys, argparse; from cloudstudio.editor.ui import cli_commands as c; "
            "from cloudstudio.bench import cli as b; "
            "p = argparse.ArgumentParser(); s = p.add_subparsers(); c.add_parsers(s); "
            "b.add_editor_parser(s.add_parser('bench').add_subparsers()); "
            "print(','.join(m for m in ('torch', 'open3d', 'cv2', 'pycolmap') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
    parser = argparse.ArgumentParser()
    add_editor_parser(parser.add_subparsers(dest="suite"))
    assert parser.parse_args(["editor", "proj"]).train_seconds == 60.0


def test_screenshot_waits_for_the_right_thing(tmp_path) -> None:
    assert screenshot_script(tmp_path / "a.png", 3.0, True)[0] == {"do": "wait", "seconds": 3.0}
    assert screenshot_script(tmp_path / "a.png", None, True)[0]["do"] == "wait_field"
    assert screenshot_script(tmp_path / "a.png", None, False)[0]["do"] == "wait_proxy"
    assert [a["do"] for a in screenshot_script(tmp_path / "a.png", None, False)][1:] == ["screenshot", "quit"]


def test_script_parsing_rejects_bad_input(tmp_path) -> None:
    import pytest
    from cloudstudio.io.errors import InputError
    assert parse_script('[{"do": "quit"}]') == [{"do": "quit"}]
    f = tmp_path / "s.json"
    f.write_text('[{"do": "wait", "seconds": 1}]')
    assert parse_script(str(f)) == [{"do": "wait", "seconds": 1}]
    for bad in ("[{not json", '{"do": "quit"}', '[{"seconds": 1}]'):
        with pytest.raises(InputError):
            parse_script(bad)
