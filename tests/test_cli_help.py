"""The command lines explain themselves: versions, defaults and help on every option,
choices for every enumerated option, the scene list, and ``calibrate [fit options]``."""

import argparse
import inspect
import pathlib
import re

import pytest

import calibrate.cli as calibrate_cli
import jaxsph.cli as jaxsph_cli
from jaxsph.scenes import SCENES

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return {}


def _options(parser):
    """(subcommand, action) for every option of every subcommand, help and version aside."""
    for name, sub in _subparsers(parser).items():
        for action in sub._actions:
            if not isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
                yield name, action


@pytest.mark.parametrize("module", [jaxsph_cli, calibrate_cli], ids=["jaxsph", "calibrate"])
def test_version_is_the_packaged_version(module, capsys):
    version = re.search(r'^version = "(.+)"', (ROOT / "pyproject.toml").read_text(), re.M)[1]
    with pytest.raises(SystemExit) as exit_:
        module.main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"{module.build_parser().prog} {version}"


@pytest.mark.parametrize(
    "module,enumerated",
    [
        # jaxsph run's SCENE is a name or a case file: its help names the scenes.
        (jaxsph_cli, {"--dim", "--model", "--precision", "--walls"}),
        (calibrate_cli, {"--dim", "--model", "--precision", "--param", "--estimator",
                         "--ad-mode"}),
    ],
    ids=["jaxsph", "calibrate"],
)  # fmt: skip
def test_every_option_has_help_and_enumerated_ones_have_choices(module, enumerated):
    seen = set()
    for sub, action in _options(module.build_parser()):
        name = action.option_strings[0] if action.option_strings else action.dest
        if action.help == argparse.SUPPRESS:
            continue
        assert action.help, f"{sub} {name} has no help text"
        if name in enumerated:
            seen.add(name)
            assert action.choices, f"{sub} {name} takes a name but lists no choices"
            assert action.default is None or action.default in action.choices
    assert seen == enumerated


def test_help_shows_the_defaults_and_that_the_two_programs_differ(capsys):
    for main, argv, shown in (
        (jaxsph_cli.main, ["run", "--help"], ["(default: float32)", "(default: 20",
                                              "(default: les)", "(default: 0.02)",
                                              "float64 and nx 10"]),
        (calibrate_cli.main, ["fit", "--help"], ["(default: float64)", "(default: 10)",
                                                 "(default: 15)", "(default: cs,t0)",
                                                 "float32 and nx 20"]),
    ):  # fmt: skip
        with pytest.raises(SystemExit):
            main(argv)
        text = " ".join(capsys.readouterr().out.split())
        for s in shown:
            assert s in text, s


def test_scenes_lists_every_scene_with_its_defaults(capsys):
    assert jaxsph_cli.main(["scenes"]) == 0
    text = capsys.readouterr().out
    for name, build in SCENES.items():
        assert f"{name}: " in text
        for p in inspect.signature(build).parameters.values():
            assert f"{p.name}={p.default!r}" in text
    assert "nx=20" in text and "column_width=0.146" in text


def test_calibrate_without_a_subcommand_runs_fit(monkeypatch):
    seen = []
    monkeypatch.setattr(calibrate_cli, "cmd_fit", lambda a: seen.append(a) or 0)
    assert calibrate_cli.main(["--nx", "6", "--iterations", "0"]) == 0
    assert calibrate_cli.main([]) == 0
    (given, bare) = seen
    assert (given.command, given.nx, given.iterations) == ("fit", 6, 0)
    assert (bare.command, bare.nx, bare.precision, bare.params) == ("fit", 10, "float64", "cs,t0")
