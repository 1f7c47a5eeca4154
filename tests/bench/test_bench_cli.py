"""bench/cli.py: every `cloudstudio bench` suite is registered from bench/, in the order the help
lists them, and the product's CLI builds without bench when it is not installed."""

from __future__ import annotations

import argparse
import sys

import pytest
from cloudstudio import cli

SUITES = ["sfm", "hashgrid", "nerf", "nerf-lockstep", "calibration", "panoptic", "panoptic-real", "export",
          "edit", "session", "editor"]


def _subcommands(parser: argparse.ArgumentParser) -> dict:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def test_every_suite_is_registered_in_order_with_its_flags() -> None:
    bench = _subcommands(cli.build_parser())["bench"]
    assert list(_subcommands(bench)) == SUITES
    parser = cli.build_parser()
    args = parser.parse_args(["bench", "sfm", "--scene", "synthetic", "--first-octave", "-1", "--refine-pp", "no"])
    assert (args.suite, args.scene, args.first_octave, args.refine_pp, args.max_side) == ("sfm", "synthetic", -1,
                                                                                          "no", None)
    args = parser.parse_args(["bench", "panoptic", "--scene", "bench-room", "--source", "nerf"])
    assert (args.minutes, args.source, args.scale, args.no_sweep) == (3.0, "nerf", None, False)
    args = parser.parse_args(["bench", "panoptic-real", "--work", "w"])
    assert (args.capture, args.minutes, args.image_scale) == ("all", 3.0, 0.25)
    args = parser.parse_args(["bench", "edit", "--scene", "room-living-1", "--op", "delete", "--json", "j"])
    assert (args.scene, args.op) == ("room-living-1", "delete") and callable(args.func)
    args = parser.parse_args(["bench", "session"])
    assert (args.viewers, args.seconds, args.scene_mb, args.nat) == (3, 10.0, 8.0, None)
    args = parser.parse_args(["bench", "editor", "proj"])
    assert (args.train_seconds, args.field_size, args.json) == (60.0, 320, "bench/results/editor.json")
    # each suite's func runs its own module's main (imported only then)
    assert all(callable(parser.parse_args(argv).func) for argv in (
        ["bench", "hashgrid"], ["bench", "export", "--project", "p", "--json", "j"]))


def test_the_cli_builds_without_bench(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "cloudstudio.bench.cli", None)  # as if bench/ were not installed
    commands = _subcommands(cli.build_parser())
    assert "bench" not in commands and {"train", "segment", "export", "edit"} <= set(commands)


def test_a_broken_bench_module_is_not_hidden(monkeypatch) -> None:
    import cloudstudio.bench.cli as bench_cli

    def broken(sub):
        import cloudstudio_no_such_dependency  # noqa: F401
    monkeypatch.setattr(bench_cli, "add_parsers", broken)
    with pytest.raises(ModuleNotFoundError):
        cli.build_parser()
