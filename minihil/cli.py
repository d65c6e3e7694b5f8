"""Command lines built from a dataclass of settings: one flag per field, ``--help`` prints each
field's docstring and default (STYLE.md: "one dataclass of settings per command").

A settings class reads like this; the string literal under a field is its help text::

    @dataclasses.dataclass
    class Config:
        steps: int = 1000
        \"\"\"Adam steps\"\"\"
        lr: Optional[float] = None
        \"\"\"learning rate (None: the paper's value for the task)\"\"\"
        gif: bool = True
        \"\"\"save rollout.gif\"\"\"

    cfg = parse_dataclass(Config, ["--steps", "10", "--no-gif"])

Supported field types: ``int``, ``float``, ``str``, ``bool`` (``--flag`` / ``--no-flag``) and
``Optional[...]`` of those (``None`` as the default usually means "the paper's value"). Field
``some_name`` is the flag ``--some-name``. Layer 0: standard library only.

A number's allowed range sits with its field, in one place: ``steps: int = cli.field(1000, low=1)``
(``cli.field`` is ``dataclasses.field`` with the range in its metadata). The parser refuses a value
outside it with argparse's usage error naming the flag, ``--help`` prints it, and ``check(cfg)``
applies the same ranges to a settings object built in Python. Floats must always be finite (NaN and
inf are refused whatever the range).
"""
import argparse
import ast
import dataclasses
import inspect
import math
import sys
import textwrap
import types
import typing

SUPPORTED = (int, float, str, bool)


@dataclasses.dataclass(frozen=True)
class Range:
    """Allowed values of a number: ``low <= x <= high`` (``None``: no bound); ``low_open``: ``x > low``."""
    low: typing.Optional[float] = None
    high: typing.Optional[float] = None
    low_open: bool = False

    def text(self) -> str:
        """How ``--help`` and errors say it: ``>= 0``, ``> 0``, ``in [0, 1]``."""
        lo = None if self.low is None else ("> " if self.low_open else ">= ") + f"{self.low:g}"
        if self.high is None:
            return lo or "any finite number"
        if self.low is None:
            return f"<= {self.high:g}"
        return f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}]"

    def problem(self, value) -> typing.Optional[str]:
        """What is wrong with ``value`` (None when it is allowed)."""
        if isinstance(value, float) and not math.isfinite(value):
            return f"must be a finite number ({self.text()}), got {value}"
        if ((self.low is not None and (value <= self.low if self.low_open else value < self.low))
                or (self.high is not None and value > self.high)):
            return f"must be {self.text()}, got {value}"
        return None


FINITE = Range()  # every float field without a stated range: finite, nothing more


def field(default=dataclasses.MISSING, *, low=None, high=None, low_open=False, **kw):
    """``dataclasses.field`` of a number with its allowed range (see ``Range``), e.g.
    ``utd: float = cli.field(1.0, low=0, low_open=True, high=100)``."""
    metadata = dict(kw.pop("metadata", {}) or {}, range=Range(low, high, low_open))
    return dataclasses.field(default=default, metadata=metadata, **kw)


def field_range(f: dataclasses.Field, kind) -> typing.Optional[Range]:
    """A field's Range: the one given to ``field``; floats without one must still be finite."""
    r = f.metadata.get("range")
    return r if r is not None else (FINITE if kind is float else None)


def flag(name: str) -> str:
    """Field ``some_name`` -> ``--some-name``."""
    return "--" + name.replace("_", "-")


def check(cfg) -> None:
    """Apply every field's range (and finiteness of floats) to a settings object; ValueError naming
    the flag and what it expects. ``None`` (the paper's value) always passes."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        kind, optional = field_type(hints[f.name], f.name)
        if value is None and optional:
            continue
        if kind in (int, float) and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError(f"{flag(f.name)} must be a number ({kind.__name__}), got {value!r}")
        if kind is int and not isinstance(value, int):
            raise ValueError(f"{flag(f.name)} must be a whole number, got {value!r}")
        r = field_range(f, kind)
        problem = r.problem(float(value) if kind is float else value) if r is not None else None
        if problem:
            raise ValueError(f"{flag(f.name)} {problem}")


def ranged(kind, low=None, high=None, low_open=False):
    """An argparse ``type=`` for a hand-written parser: ``kind`` (int or float) within the range,
    floats finite; e.g. ``add_argument("--skill", type=cli.ranged(float, 0, 1, low_open=True))``."""
    return _typed(kind, Range(low, high, low_open))


def _whole_float(text):
    """``"1e6"`` -> ``1000000``; None when ``text`` is not a whole number written as a float."""
    try:
        x = float(text)
    except ValueError:
        return None
    return int(x) if math.isfinite(x) and x.is_integer() else None


def _typed(kind, r: typing.Optional[Range]):
    """argparse's ``type=``: parse, then refuse values outside the range (argparse names the flag)."""
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            value = _whole_float(text) if kind is int else None  # "1e6" for an int: 1000000
            if value is None:
                raise argparse.ArgumentTypeError(f"invalid {kind.__name__} value: {text!r}") from None
        problem = r.problem(value) if r is not None else None
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return value
    parse.__name__ = kind.__name__  # argparse's own messages name the type
    return parse


def field_docs(cls) -> dict:
    """``{field name: docstring}`` from the string literal under each field of a dataclass.

    Read from the class's source with ``ast`` (no regex over lines); a class whose source cannot
    be found (e.g. typed into a REPL) has no docs: ``{}``.
    """
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    node = next((n for n in ast.parse(source).body if isinstance(n, ast.ClassDef)), None)
    if node is None:
        return {}
    docs = {}
    for field, nxt in zip(node.body, node.body[1:]):
        if (isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[field.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


def field_type(annotation, name="?") -> tuple:
    """``(base type, optional)`` of a field annotation: ``Optional[int]`` -> ``(int, True)``.

    Raises ValueError for a type the command line cannot express (lists, unions of two types, ...).
    """
    optional = False
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        optional = len(args) < len(typing.get_args(annotation))
        annotation = args[0] if len(args) == 1 else annotation
    if annotation not in SUPPORTED:
        raise ValueError(f"field {name!r}: type {annotation!r} has no command-line form; "
                         f"expected one of int, float, str, bool or Optional[...] of them")
    return annotation, optional


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults after each flag; the description printed as written (docstrings are hand-wrapped)."""


def dataclass_parser(cls, prog=None, description=None, choices=None,
                     suppress_defaults=False) -> argparse.ArgumentParser:
    """An ``argparse.ArgumentParser`` with one flag per field of the dataclass ``cls``.

    cls: a dataclass type; its fields without a default become required flags.
    prog, description: as for ``argparse.ArgumentParser`` (description defaults to the class's
        docstring); the description is printed as written.
    choices: ``{field name: allowed values}``; any other value is refused with argparse's error
        ("invalid choice: ... (choose from ...)") and exit code 2.
    suppress_defaults: leave out every flag not given, so ``vars(parser.parse_args(argv))`` holds
        exactly the fields set on the command line.
    Raises ValueError when ``cls`` is not a dataclass, a field type is not supported, or
    ``choices`` names a field that does not exist.
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"dataclass_parser expects a dataclass type, got {cls!r}")
    fields = [f for f in dataclasses.fields(cls) if f.init]
    choices = dict(choices or {})
    unknown = set(choices) - {f.name for f in fields}
    if unknown:
        raise ValueError(f"choices for unknown fields {sorted(unknown)}; fields of {cls.__name__}: "
                         f"{', '.join(f.name for f in fields)}")
    if description is None and cls.__doc__ and not cls.__doc__.startswith(cls.__name__ + "("):
        description = cls.__doc__  # (a dataclass without a docstring gets its signature as __doc__)
    parser = argparse.ArgumentParser(prog=prog, description=description, formatter_class=_HelpFormatter)
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in fields:
        kind, _ = field_type(hints[f.name], f.name)
        name = flag(f.name)
        default = _default(f)
        extra = {"required": True} if default is dataclasses.MISSING else {"default": default}
        if suppress_defaults:
            extra = {"default": argparse.SUPPRESS}
        # (argparse %-formats help strings, and prints no default for an empty help)
        text = (docs.get(f.name) or kind.__name__).replace("%", "%%")
        r = field_range(f, kind) if kind in (int, float) else None
        if r is not None and r is not FINITE:
            text += f"; {r.text()}"
        if kind is bool:
            parser.add_argument(name, action=argparse.BooleanOptionalAction, help=text, dest=f.name, **extra)
        else:
            allowed = choices.get(f.name)
            parser.add_argument(name, type=kind if r is None else _typed(kind, r), help=text, dest=f.name,
                                choices=None if allowed is None else list(allowed), **extra)
    return parser


def parse_dataclass(cls, argv=None, **kw):
    """An instance of the dataclass ``cls`` from the command line ``argv`` (default ``sys.argv[1:]``).

    ``kw`` goes to ``dataclass_parser`` (prog, description, choices). Bad flags or values exit with
    argparse's usage error (code 2), as every command line does; ``--help`` prints and exits 0.
    """
    return cls(**vars(dataclass_parser(cls, **kw).parse_args(argv)))


def run_command(prog: str, body, errors=(ValueError,)) -> int:
    """A command's body with its failures as messages: ``errors`` (bad input, a damaged file) and
    OSError (an --out that cannot be written, a full disk) print one line on stderr, naming
    ``prog``, and give exit code 1; anything else is a bug and keeps its traceback. 0 when
    ``body()`` returns (whatever it returns)."""
    try:
        body()
    except errors as err:
        print(f"{prog}: {err}", file=sys.stderr, flush=True)
        return 1
    except OSError as err:
        print(f"{prog}: {err.strerror or err}: {err.filename or ''}", file=sys.stderr, flush=True)
        return 1
    return 0
