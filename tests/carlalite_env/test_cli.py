"""carlalite_env/cli.py: a dataclass of options -> argparse, with presets, and CLIs of subcommands."""
from __future__ import annotations

import dataclasses

import pytest

from carlalite_env.cli import REQUIRED, build_parser, option, parse_command, parse_config


@dataclasses.dataclass(frozen=True, kw_only=True)
class Opts:
    inputs: tuple[str, ...] = option(REQUIRED, "files to read", positional=True)
    out: str = option(REQUIRED, "where to write")
    steps: int = option(8, "steps (~20 % of them warm-up)")
    quick: bool = option(False, "a quick look")
    seeds: tuple[int, ...] = option((0, 1), "reset seeds")
    extra: tuple[str, ...] = option((), "more rows")
    size: tuple[int, int] | None = option(None, "H W")
    split: str = option("train", "split", choices=("train", "test"))
    run: tuple[str, ...] = option((), "repeatable", repeat=True)


def parse(argv, presets=None):
    return parse_config(Opts, prog="x", description="d", presets=presets, argv=argv)


def test_fields_become_flags_of_their_type():
    o = parse(["a", "b", "--out", "o", "--steps", "3", "--quick", "--seeds", "5", "--extra", "--size", "72", "128",
               "--run", "r1", "--run", "r2"])
    assert o == Opts(inputs=("a", "b"), out="o", steps=3, quick=True, seeds=(5,), extra=(), size=(72, 128),
                     run=("r1", "r2"))
    assert parse(["a", "--out", "o"]) == Opts(inputs=("a",), out="o")  # the dataclass defaults
    assert parse(["a", "--out", "o", "--no-quick"]).quick is False


def test_bad_input_is_refused_and_help_names_defaults_and_choices(capsys):
    for argv in (["--out", "o"], ["a"], ["a", "--out", "o", "--split", "val"], ["a", "--out", "o", "--size", "1"]):
        with pytest.raises(SystemExit):
            parse(argv)
    assert "invalid choice: 'val' (choose from 'train', 'test')" in capsys.readouterr().err
    text = build_parser(Opts, prog="x", description="d").format_help()
    assert "~20 % of them warm-up) (default 8)" in text and "where to write (required)" in text
    assert "{train,test}" in text and "--no-quick" in text and "(default: None)" not in text


def test_preset_then_flags_override():
    presets = {"small": {"_doc": "a few steps", "steps": 2, "quick": True}}
    assert parse(["a", "--out", "o", "--preset", "small"], presets) == Opts(inputs=("a",), out="o", steps=2, quick=True)
    assert parse(["a", "--out", "o", "--preset", "small", "--steps", "4"], presets).steps == 4
    assert parse(["a", "--out", "o", "--preset", "small", "--no-quick"], presets).quick is False
    assert "small: a few steps" in build_parser(Opts, prog="x", description="d", presets=presets).format_help()


@dataclasses.dataclass(frozen=True, kw_only=True)
class Other:
    n: int = option(1, "n")


def test_subcommands_parse_into_their_own_options():
    commands = {"first": (Opts, "the first"), "other": (Other, "the other")}
    assert parse_command(commands, prog="x", description="d", argv=["other", "--n", "3"]) == ("other", Other(n=3))
    name, o = parse_command(commands, prog="x", description="d", argv=["first", "a", "--out", "o"])
    assert name == "first" and o == Opts(inputs=("a",), out="o")
    with pytest.raises(SystemExit):
        parse_command(commands, prog="x", description="d", argv=[])
