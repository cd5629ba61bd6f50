"""The command line's help and usage errors: every command listed, every flag explained with its default, every
choice named, a wrong name a usage error (exit 2) rather than a traceback."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from planner_service import cli
from planner_service.bench import cli as bench_cli
from planner_service.config import COMMANDS, DTYPE_ALIASES, DTYPE_NAMES, ENGINES, PRESETS
from planner_service.server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
SWITCHES = (argparse._StoreTrueAction, argparse._HelpAction)  # on/off: off by default, nothing to state


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _parsers() -> dict[str, argparse.ArgumentParser]:
    """Every parser a user reaches: each subcommand's and bench's own (`planner-service bench --help`)."""
    return {**_subparsers(cli.build_parser()), "bench (its flags)": bench_cli.parser()}


def _required(parser: argparse.ArgumentParser, action: argparse.Action) -> bool:
    groups = [g for g in parser._mutually_exclusive_groups if g.required and action in g._group_actions]
    return action.required or bool(groups)


def test_the_top_level_help_lists_every_command_with_its_description():
    text = " ".join(cli.build_parser().format_help().split())  # unwrapped
    for name, parser in _subparsers(cli.build_parser()).items():
        assert name in text
        help_line = " ".join(parser.description.rstrip(".").split())
        assert help_line[1:] in text, name  # the description is the help line, capitalised
    assert set(_subparsers(cli.build_parser())) == set(COMMANDS)
    assert "|" not in cli.DESCRIPTION


@pytest.mark.parametrize("name", list(_parsers()))
def test_every_action_of_every_parser_has_help(name):
    for action in _parsers()[name]._actions:
        assert action.help and action.help.strip(), (name, action.dest)


@pytest.mark.parametrize("name", list(_parsers()))
def test_every_option_that_takes_a_value_states_its_default(name):
    parser = _parsers()[name]
    formatter = cli.HelpFormatter(parser.prog)
    for action in parser._actions:
        if not action.option_strings or isinstance(action, SWITCHES) or _required(parser, action):
            continue
        assert "default" in formatter._get_help_string(action), (name, action.dest)


@pytest.mark.parametrize("name", list(_parsers()))
def test_every_choice_is_named_in_the_help(name):
    parser = _parsers()[name]
    text = parser.format_help()
    for action in parser._actions:
        for choice in action.choices or ():
            if not isinstance(action, argparse._SubParsersAction):
                assert str(choice) in text, (name, action.dest, choice)
        if action.type is cli.device_arg:
            assert "cpu, cuda or cuda:N" in action.help


def test_the_name_flags_offer_the_vocabulary():
    subs = _subparsers(cli.build_parser())
    flags = {a.dest: a for p in [*subs.values(), bench_cli.parser()] for a in p._actions}
    assert list(flags["preset"].choices) == list(PRESETS)
    assert list(flags["dtype"].choices) == [*DTYPE_NAMES, *DTYPE_ALIASES]
    assert list(flags["engine"].choices) == list(ENGINES)


def test_serve_help_states_the_settings_defaults():
    actions = {a.dest: a for a in _subparsers(cli.build_parser())["serve"]._actions}
    fields = Settings.model_fields
    stated = [dest for dest in actions if dest in fields and fields[dest].default is not None]
    assert len(stated) >= 9
    for dest in stated:
        assert f"(default: PLANNER_{dest.upper()}, else {fields[dest].default})" in actions[dest].help, dest


def test_the_default_checkpoint_the_help_names_is_committed():
    for command in ("serve", "plan"):
        help_text = next(a.help for a in _subparsers(cli.build_parser())[command]._actions if a.dest == "checkpoint")
        assert "the embedded default weights/demo" in help_text
    assert (ROOT / "weights" / "demo" / "manifest.json").exists()


WRONG_NAMES = [
    ["make-demo", "--preset", "nope", "out"],
    ["check-equivalence", "--preset", "nope"],
    ["train-demo", "out", "--preset", "nope"],
    ["import-wan", "--dit", "d", "--vae", "v", "--preset", "nope", "out"],
    ["strip", "in", "out", "--dtype", "fp8"],
    ["serve", "--dtype", "float64"],
    ["plan", "--synthetic", "--engine", "turbo"],
    ["serve", "--engine", "turbo"],
    ["serve", "--device", "gpu"],
    ["plan", "--synthetic", "--device", "cuda:x"],
    ["serve", "--log-level", "loud"],
    ["bench", "--preset", "nope"],
    ["bench", "--dtype", "fp8"],
    ["bench", "--engine", "turbo"],
    ["bench", "--engines", "eager,turbo"],
    ["bench", "--paths", "action,fast"],
    ["bench", "--device", "gpu"],
    ["bench", "--plot"],  # a file to plot into is needed
]


@pytest.mark.parametrize("argv", WRONG_NAMES, ids=" ".join)
def test_a_wrong_name_is_a_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: planner-service") and "error: " in err and "Traceback" not in err


def test_a_wrong_preset_from_the_shell_is_a_usage_line_not_a_traceback(tmp_path):
    done = subprocess.run([sys.executable, "-m", "planner_service.cli", "make-demo", "--preset", "nope",
                           str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "invalid choice: 'nope'" in done.stderr and "demo" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("device", ["cpu", "cuda", "cuda:1"])
def test_the_device_forms_parse(device):
    assert cli.build_parser().parse_args(["serve", "--device", device]).device == device


def test_bench_name_lists_parse_to_lists():
    args = bench_cli.parser().parse_args(["--engines", "compile,cuda-graph"])
    assert args.paths == ["action", "joint", "imagine", "nomask"] and args.engines == ["compile", "cuda-graph"]
    assert bench_cli.parser().parse_args(["--paths", "action"]).paths == ["action"]


def test_eval_demo_refuses_zero_closed_loop_episodes_before_any_work(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.build_parser().parse_args(["eval-demo", "weights/demo", "--episodes", "0"])
    assert exit_.value.code == 2 and "--episodes: must be at least 1" in capsys.readouterr().err
