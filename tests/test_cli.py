"""The fleetmap command explains itself: help for every flag with defaults and the registries'
choices, and one-line errors for bad input that leave nothing behind."""

import argparse
import time

import pytest

from fleetmap.experiments.cli import _build_parser, main
from fleetmap.merger.strategies import available_strategies
from fleetmap.sim.config import BUILTIN_WORLDS
from fleetmap.transport.encodings import ENCODINGS


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    found = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found[name] = sub
                found.update({f"{name} {k}": v for k, v in _subparsers(sub).items()})
    return found


def test_every_flag_of_every_command_has_a_line_of_help():
    for name, sub in _subparsers(_build_parser()).items():
        for action in sub._actions:
            if isinstance(action, argparse._SubParsersAction):
                continue
            assert action.help, f"fleetmap {name} {action.option_strings or action.dest}"


def test_run_help_lists_every_registered_choice_and_the_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in [*BUILTIN_WORLDS, *available_strategies(), *ENCODINGS]:
        assert name in text, name
    assert "number of robots (default: 3)" in text
    assert "(default: 1800.0)" in text and "(default: greedy)" in text
    assert "output folder (default: the config's run.out_dir, else out)" in text


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "--robots", "0"], "--robots: a number of robots must be 1..1000, got 0"),
        (["run", "--strategy", "nope"], "merger.strategy must be one of"),
        (["run", "--world", "nosuchworld"], "sim.world 'nosuchworld' is neither a built-in world"),
        (["run", "--world", "/nonexistent/map.yaml"], "sim.world: /nonexistent/map.yaml does not"),
        (["run", "--encoding", "zip"], "run.encoding must be one of"),
    ],
)
def test_a_bad_run_gives_one_line_and_leaves_no_folder(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    started = time.process_time()
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not out.exists()
    assert time.process_time() - started < 5.0  # no run was started


def test_robots_in_a_file_may_be_a_number(tmp_path):
    from fleetmap.experiments.config import load_config

    path = tmp_path / "c.toml"
    path.write_text("[run]\nrobots = 3\n")
    assert load_config(path).run.robots == ("r0", "r1", "r2")
    path.write_text("[run]\nrobots = -1\n")
    with pytest.raises(ValueError, match=r"c.toml: run.robots: a number of robots must be"):
        load_config(path)


def test_out_that_is_a_file_and_a_missing_run_folder_are_one_line_errors(tmp_path, capsys):
    afile = tmp_path / "file"
    afile.write_text("")
    assert main(["run", "--out", str(afile)]) == 2
    assert capsys.readouterr().err == (
        f"fleetmap run: error: --out {afile} is a file: give a folder to write the outputs into\n"
    )
    assert main(["score", str(tmp_path / "m.yaml"), "--run", str(tmp_path / "none")]) == 2
    assert capsys.readouterr().err == (
        f"fleetmap score: error: --run {tmp_path / 'none'} is "
        "no finished run folder: no metrics.json\n"
    )
