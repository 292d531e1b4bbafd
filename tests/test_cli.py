"""The conventions every command shares (cam4docc/arguments.py)."""

import pytest

from cam4docc.cli import COMMANDS, main
from cam4docc.errors import UserError


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_help_shows_an_example(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert f"example:\n  cam4docc {command} " in text


@pytest.mark.parametrize("argv, new", [
    (["build", "--dataroot", "d", "--version", "v", "--out", "o", "--set", "build.box_mode=hull"], "SECTION.KEY=VALUE"),
    (["synth", "--out", "o", "--option", "num_pedestrians=5"], "world.num_pedestrians=5"),
    (["predict", "--data", "b", "--out", "o", "--instances", "min_mass=5"], "instances.min_mass=5"),
    (["ocfnet-star", "--ocfnet", "a", "--powerbev", "b", "--out", "o", "--data", "d", "--instances", "window=3"],
     "instances.min_mass=5"),
    (["eval", "--gt", "built", "--pred", "p", "--task", "1"], "--data BUILT"),
    (["viz", "--gt", "built", "--sequence", "s"], "--data BUILT"),
])
def test_old_spellings_stop_with_one_line_naming_the_new_one(argv, new, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "is gone" in error[0] and new in error[0], error


def test_overrides_name_a_section_of_the_command(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "w"), "num_pedestrians=5"]) == 2
    error = capsys.readouterr().err
    assert "'num_pedestrians=5'" in error and "SECTION one of world" in error
    assert main(["profile", "--config", "tiny", "--no-train-step", "voxel_channels=3"]) == 2
    assert "SECTION one of model" in capsys.readouterr().err


def test_debug_shows_the_lower_layer_cause(tmp_path, capsys):
    argv = ["synth", "--out", str(tmp_path / "w"), "--scenes", "0"]
    assert main(argv) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    with pytest.raises(UserError) as error:
        main([*argv, "--debug"])
    assert isinstance(error.value.__cause__, ValueError) and "num_scenes" in str(error.value.__cause__)


def test_demo_takes_its_config_fields_as_overrides(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "d"), "demo.no_such_field=1"]) == 2
    assert "demo.no_such_field" in capsys.readouterr().err and not (tmp_path / "d").exists()


def test_eval_takes_its_config_fields_as_overrides():
    from cam4docc.cli import build_parser
    from cam4docc.engine.eval_cli import eval_config

    argv = ["eval", "--data", "built", "--pred", "p", "--task", "3", "eval.iou_threshold=0.5"]
    config = eval_config(build_parser(argv).parse_args(argv))
    assert (config.task, config.iou_threshold, config.split) == (3, 0.5, "val")
    argv[-1] = "eval.no_such_field=1"
    with pytest.raises(UserError, match="eval.no_such_field"):
        eval_config(build_parser(argv).parse_args(argv))
