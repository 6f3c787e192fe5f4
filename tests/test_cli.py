"""Command-line help: generated from the configuration's definitions, every key listed with its default."""

from __future__ import annotations

import dataclasses
import re

import pytest

from tdmpc2.cli import main
from tdmpc2.config import CHOICES, HELP_GROUPS, KEY_HELP, Config, parse_overrides
from tdmpc2.usage import BENCH_KEYS, COMMANDS, allowed_text, default_text

FIELDS = [f.name for f in dataclasses.fields(Config)]


def test_every_config_key_has_a_help_entry_and_group():
    assert set(KEY_HELP) == set(FIELDS), "add new Config fields to config.KEY_HELP (group, meaning)"
    for key, entry in KEY_HELP.items():
        assert entry[0] in HELP_GROUPS, f"{key}: unknown group {entry[0]!r}"
        assert entry[1] and "\n" not in entry[1], f"{key}: one line of meaning"
    assert {entry[0] for entry in KEY_HELP.values()} == set(HELP_GROUPS)  # no empty group


@pytest.mark.parametrize("key", FIELDS)
def test_shown_default_is_the_default(key):
    """What the help shows as the default, typed back on the command line, gives the Config default."""
    default = getattr(Config(), key)
    assert getattr(parse_overrides([f"{key}={default_text(key)}"]), key) == default


@pytest.mark.parametrize("key", sorted(CHOICES))
def test_allowed_values_come_from_the_parser_tables(key):
    text = allowed_text(key)
    for choice in CHOICES[key]:
        assert ("none" if choice is None else str(choice)) in text


@pytest.mark.parametrize("command", ["train", "evaluate", "eval", "describe", "bench"])
@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_command_help_lists_every_key_with_its_default(command, flag, capsys):
    assert main([command, flag]) == 0
    out = capsys.readouterr().out
    for group in HELP_GROUPS:
        assert f"\n{group}:\n" in out
    for key in FIELDS:
        line = re.search(rf"^  {key}=(\S+) +\[([^\]]+)\] (.+)$", out, flags=re.M)
        assert line, f"{key} missing from `tdmpc2 {command} {flag}`"
        assert line[1] == default_text(key) and line[2] == allowed_text(key)
    assert ("repeats=10" in out and "loop_steps=0" in out) == (command == "bench")


def test_bench_help_defaults_are_the_ones_bench_uses(capsys):
    assert main(["bench", "--help"]) == 0
    out = capsys.readouterr().out
    for key, extra in BENCH_KEYS.items():
        assert f"  {key}={extra.default} " in out


def test_help_after_other_keys_and_help_command(capsys):
    assert main(["train", "task=cartpole-balance", "help"]) == 0
    assert main(["help", "train"]) == 0
    outs = capsys.readouterr().out.split("usage: ")
    assert outs[1] == outs[2] and outs[1].startswith("tdmpc2 train")


def test_main_help_lists_the_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in COMMANDS:
        assert re.search(rf"^  {command} ", out, flags=re.M)
    assert main(["tasks", "--help"]) == 0
    assert "Takes no keys" in capsys.readouterr().out


def test_unknown_command_suggests_the_closest(capsys):
    assert main(["trian"]) == 2
    assert "Did you mean: train?" in capsys.readouterr().err
