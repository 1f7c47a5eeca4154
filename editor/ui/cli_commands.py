"""`cloudstudio edit`: the editor window (its measurements, `cloudstudio bench editor`, are
registered by bench/cli.py).

Import-light: Open3D and torch load only when a command runs, so `cloudstudio --help` stays
instant. ``add_parsers(sub)`` adds `edit`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub) -> None:
    p = sub.add_parser("edit", help="open the editor window (GUI) on a project",
                       description="Open the cloudstudio editor on PROJECT (default: the last project, "
                       "else the demo project, else an empty window with Open buttons).")
    p.add_argument("project", nargs="?", default=None, help="project folder (optional)")
    p.add_argument("--lang", choices=("en", "es"), default="en", help="interface language (default en)")
    p.add_argument("--screenshot", default=None,
                   help="save a PNG of the window once the field image shows (or --after), then exit")
    p.add_argument("--after", type=float, default=None, help="with --screenshot: wait this many seconds")
    p.add_argument("--script", default=None,
                   help="JSON list of actions (or a file holding one) to drive the editor; see editor/ui/script.py")
    p.add_argument("--field-size", type=int, default=320,
                   help="longest side in px of the full-resolution field render (default 320)")
    p.set_defaults(func=cmd_edit)


def cmd_edit(args: argparse.Namespace) -> int:
    from cloudstudio.editor.ui.app import run_editor
    return run_editor(Path(args.project) if args.project else None, args.lang,
                      Path(args.screenshot) if args.screenshot else None, args.after, args.script,
                      args.field_size)


def main(argv=None) -> int:
    """`python -m cloudstudio.editor.ui.cli_commands edit ...` (the same as `cloudstudio edit`)."""
    parser = argparse.ArgumentParser(prog="cloudstudio")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parsers(sub)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    import sys
    sys.exit(main())
