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
"""
import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing

SUPPORTED = (int, float, str, bool)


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
        flag = "--" + f.name.replace("_", "-")
        default = _default(f)
        extra = {"required": True} if default is dataclasses.MISSING else {"default": default}
        if suppress_defaults:
            extra = {"default": argparse.SUPPRESS}
        # (argparse %-formats help strings, and prints no default for an empty help)
        text = (docs.get(f.name) or kind.__name__).replace("%", "%%")
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, help=text, dest=f.name, **extra)
        else:
            allowed = choices.get(f.name)
            parser.add_argument(flag, type=kind, help=text, dest=f.name,
                                choices=None if allowed is None else list(allowed), **extra)
    return parser


def parse_dataclass(cls, argv=None, **kw):
    """An instance of the dataclass ``cls`` from the command line ``argv`` (default ``sys.argv[1:]``).

    ``kw`` goes to ``dataclass_parser`` (prog, description, choices). Bad flags or values exit with
    argparse's usage error (code 2), as every command line does; ``--help`` prints and exits 0.
    """
    return cls(**vars(dataclass_parser(cls, **kw).parse_args(argv)))
