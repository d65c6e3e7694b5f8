"""minihil.cli: command lines built from a dataclass of settings."""
import dataclasses
from typing import Optional

import pytest

from minihil import cli, classifier, pretrain


@dataclasses.dataclass
class Config:
    """Settings of a toy command."""
    steps: int = 10
    """Adam steps"""
    lr: float = 3e-4
    """learning rate (100% of the paper's)"""
    task: str = "flip"
    """task: flip or insert"""
    tau: Optional[float] = None
    """target smoothing (None: the paper's value)"""
    batch: Optional[int] = None
    """batch size (None: the paper's value)"""
    gif: bool = True
    """save a gif"""
    verbose: bool = False
    """print more"""
    undocumented: int = 3


def test_field_docs_reads_the_string_under_each_field():
    docs = cli.field_docs(Config)
    assert docs["steps"] == "Adam steps"
    assert docs["tau"] == "target smoothing (None: the paper's value)"
    assert docs["verbose"] == "print more"
    assert "undocumented" not in docs
    assert set(docs) == {f.name for f in dataclasses.fields(Config)} - {"undocumented"}


def test_defaults_and_types():
    cfg = cli.parse_dataclass(Config, [])
    assert cfg == Config()
    cfg = cli.parse_dataclass(Config, ["--steps", "7", "--lr=1e-3", "--task", "insert", "--undocumented", "4"])
    assert (cfg.steps, cfg.lr, cfg.task, cfg.undocumented) == (7, 1e-3, "insert", 4)
    assert type(cfg.steps) is int and type(cfg.lr) is float


def test_optional_fields_default_to_none_and_take_their_base_type():
    cfg = cli.parse_dataclass(Config, ["--tau", "0.01", "--batch", "64"])
    assert cfg.tau == 0.01 and type(cfg.tau) is float
    assert cfg.batch == 64 and type(cfg.batch) is int
    assert cli.parse_dataclass(Config, []).tau is None
    with pytest.raises(SystemExit):
        cli.parse_dataclass(Config, ["--batch", "many"])


def test_bools_turn_on_and_off():
    assert cli.parse_dataclass(Config, ["--no-gif"]).gif is False   # a True default can be turned off
    assert cli.parse_dataclass(Config, ["--gif"]).gif is True
    assert cli.parse_dataclass(Config, ["--verbose"]).verbose is True
    assert cli.parse_dataclass(Config, ["--verbose", "--no-verbose"]).verbose is False


def test_choices_are_refused_with_a_clear_error(capsys):
    with pytest.raises(SystemExit) as e:
        cli.parse_dataclass(Config, ["--task", "juggle"], choices={"task": ("flip", "insert")})
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--task" in err and "juggle" in err and "flip" in err and "insert" in err
    assert cli.parse_dataclass(Config, ["--task", "insert"], choices={"task": ("flip", "insert")}).task == "insert"
    with pytest.raises(ValueError, match="unknown fields"):
        cli.dataclass_parser(Config, choices={"tsk": ("flip",)})


def test_help_lists_every_field_with_its_doc_and_default(capsys):
    with pytest.raises(SystemExit) as e:
        cli.parse_dataclass(Config, ["--help"], prog="toy")
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # undo argparse's line wrapping
    assert "Settings of a toy command." in out
    for f in dataclasses.fields(Config):
        assert "--" + f.name.replace("_", "-") in out
    for doc in cli.field_docs(Config).values():
        assert doc in out
    assert "100% of the paper's" in out        # a '%' in a docstring does not break argparse
    assert "--gif, --no-gif" in out
    assert "(default: 10)" in out and "(default: None)" in out and "(default: True)" in out
    assert "int (default: 3)" in out            # an undocumented field still shows its default


def test_unsupported_types_and_non_dataclasses_are_refused():
    @dataclasses.dataclass
    class Bad:
        sizes: list = dataclasses.field(default_factory=list)
        """hidden sizes"""

    with pytest.raises(ValueError, match="sizes"):
        cli.dataclass_parser(Bad)
    with pytest.raises(ValueError, match="dataclass"):
        cli.dataclass_parser(dict)


def test_suppress_defaults_keeps_only_given_flags():
    parser = cli.dataclass_parser(Config, suppress_defaults=True)
    assert vars(parser.parse_args(["--steps", "5", "--no-gif"])) == {"steps": 5, "gif": False}


def test_the_commands_keep_their_flags_and_defaults():
    assert classifier.parse_args([]) == classifier.ClassifierConfig()
    cfg = classifier.parse_args(["--task", "insert", "--hard-examples", "--lr", "1e-3", "--views", "wrist,side"])
    assert (cfg.task, cfg.hard_examples, cfg.lr, cfg.views) == ("insert", True, 1e-3, "wrist,side")
    with pytest.raises(SystemExit):
        classifier.parse_args(["--augment", "mixup"])
    assert pretrain.parse_args([]) == pretrain.PretrainConfig()
    assert pretrain.parse_args(["--channels", "8,16", "--steps", "3"]).channels == "8,16"
    for parse, argv in ((classifier.parse_args, ["--holdout", "1"]), (classifier.parse_args, ["--lr", "nan"]),
                        (pretrain.parse_args, ["--batch-size", "0"]), (pretrain.parse_args, ["--lr=-1"])):
        with pytest.raises(SystemExit):
            parse(argv)


def test_field_ranges_are_refused_with_the_flag_named(capsys):
    @dataclasses.dataclass
    class Toy:
        rate: float = cli.field(0.5, low=0, high=1)
        """a rate"""
        n: int = cli.field(3, low=1)
        """a count"""
        free: float = 1.0
        """any finite float"""

    assert cli.parse_dataclass(Toy, ["--rate", "1", "--n", "1"]) == Toy(1.0, 1)
    for argv, text in ((["--rate", "1.5"], "--rate: must be in [0, 1], got 1.5"),
                       (["--n", "0"], "--n: must be >= 1, got 0"), (["--free=-inf"], "--free: must be a finite")):
        with pytest.raises(SystemExit):
            cli.parse_dataclass(Toy, argv)
        assert text in capsys.readouterr().err
    with pytest.raises(ValueError, match="--rate must be in"):
        cli.check(Toy(rate=-0.1))
    with pytest.raises(ValueError, match="--free must be a number"):
        cli.check(Toy(free="x"))
