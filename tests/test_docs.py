"""The docs name only things that exist.

README.md, ARCHITECTURE.md, the tutorials and the assignments' handouts and guide name files
(`minihil/dqn.py`), commands with flags (`python -m minihil.train --task flip --num-qs 2`), dotted names (`minihil.nn.Tensor`) and, in
ARCHITECTURE.md's per-module sections, functions (`save_checkpoint(run_dir, ...)`); in every doc,
data files with their folder (`minihil/weights/backbone.npz`), short dotted names
(`reward.load_classifier`, `Tensor._accum`) and calls of our own names (`impedance_wrench(...)`). Each test
below collects one kind of name from the text and checks it against the code, so a doc that
names a renamed flag or a deleted file fails CI and says which name, where.
"""

import importlib
import inspect
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = ["README.md", "ARCHITECTURE.md"] + sorted(
    os.path.join("tutorials", f) for f in os.listdir(os.path.join(ROOT, "tutorials")) if f.endswith(".py")) + sorted(
    os.path.join("assignments", f) for f in os.listdir(os.path.join(ROOT, "assignments")) if f.endswith(".md"))
# Where a bare file name (`optim.py`) may live.
SEARCH_DIRS = ["", "minihil", "tests", "benchmarks", "tutorials"]
# Files a user or a run creates; the docs name them but the repository does not hold them.
CREATED = re.compile(r"(^|/)(runs|RUN|DIR|my_\w+|demos|out|checkpoint)/|^(demos|my_demos|rollout|eval)\.|\{|<|\*"
                     r"|^assignments/selected\.json$")


def doc_text(name: str) -> str:
    with open(os.path.join(ROOT, name), encoding="utf-8") as f:
        return f.read()


def spans(text: str) -> list:
    """Every `backticked` span and every line of a fenced or indented code block."""
    out = re.findall(r"`([^`\n]+)`", text)
    fenced = re.findall(r"```[^\n]*\n(.*?)```", text, flags=re.S)
    out += [line for block in fenced for line in block.splitlines()]
    out += [line.strip() for line in text.splitlines() if line.startswith("    python ")]
    return out


def locations():
    """(doc, span) for every span of every doc."""
    return [(doc, s) for doc in DOCS for s in spans(doc_text(doc))]


# ---------------------------------------------------------------------------------------------
# 1. files

FILE = re.compile(r"(?<![\w./-])((?:[\w-]+/)*[\w-]+\.(?:py|c|h))\b")


def named_files():
    found = set()
    for doc, s in locations():
        for path in FILE.findall(s):
            if not CREATED.search(path):
                found.add((doc, path))
    return sorted(found)


def file_exists(path: str) -> bool:
    if "/" in path:
        return os.path.exists(os.path.join(ROOT, path))
    return any(os.path.exists(os.path.join(ROOT, d, path)) for d in SEARCH_DIRS)


# Data and text files the repository holds, named with their folder (`minihil/weights/backbone.npz`,
# `assignments/answers/reward-threshold.md`); a bare `results.md` is a run's output, not checked.
DATA_FILE = re.compile(r"(?<![\w./-])((?:[\w-]+/)+[\w.-]+\.(?:md|npz|json|txt|toml|csv|png))\b")


def test_every_named_data_file_exists():
    found = sorted({(doc, p) for doc, s in locations() for p in DATA_FILE.findall(s) if not CREATED.search(p)})
    assert len(found) > 5, "the docs should name the weights and the handouts; the scan found almost none"
    missing = [f"{doc}: `{p}`" for doc, p in found if not os.path.exists(os.path.join(ROOT, p))]
    assert not missing, "data files named in the docs that do not exist:\n" + "\n".join(missing)


def test_every_named_file_exists():
    files = named_files()
    assert len(files) > 20, "the docs should name the project's files; the scan found almost none"
    missing = [f"{doc}: `{path}`" for doc, path in files if not file_exists(path)]
    assert not missing, "files named in the docs that do not exist:\n" + "\n".join(missing)


# ---------------------------------------------------------------------------------------------
# 2. commands and their flags

COMMAND = re.compile(r"python (-m (minihil(?:\.\w+)+)|((?:benchmarks|tutorials)/[\w-]+\.py))((?: +[^ |;&`]+)*)")


def named_commands():
    """{(kind, target, subcommand): {(doc, flag), ...}} for every command line in the docs."""
    commands = {}
    for doc, s in locations():
        for m in COMMAND.finditer(s):
            module, script, rest = m.group(2), m.group(3), m.group(4).split()
            sub = rest[0] if rest and re.fullmatch(r"[a-z][a-z_]*", rest[0]) else None
            key = ("module", module, sub) if module else ("script", script, sub)
            flags = commands.setdefault(key, set())
            for word in rest:
                flag = re.match(r"(--[a-z][\w-]*)", word)
                if flag:
                    flags.add((doc, flag.group(1)))
    return commands


def help_text(kind: str, target: str, sub) -> tuple:
    argv = [sys.executable] + (["-m", target] if kind == "module" else [os.path.join(ROOT, target)])
    env = dict(os.environ, PYTHONPATH=ROOT, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    done = subprocess.run(argv + ([sub] if sub else []) + ["--help"], capture_output=True, text=True,
                          timeout=120, cwd=ROOT, env=env)
    return done.returncode, done.stdout + done.stderr


@pytest.fixture(scope="module")
def helps():
    commands = named_commands()
    # A script's --help is only asked when the docs give it flags: a tutorial without flags would
    # run instead (its file is checked by the first test).
    keys = sorted((k for k in commands if k[0] == "module" or commands[k]), key=str)
    with ThreadPoolExecutor(2) as pool:
        texts = dict(zip(keys, pool.map(lambda k: help_text(*k), keys)))
    return commands, texts


def test_every_named_command_runs_help(helps):
    commands, texts = helps
    assert any(k[1] == "minihil.train" for k in commands), "the scan found no `python -m minihil.train` in the docs"
    broken = []
    for (kind, target, sub), (code, text) in texts.items():
        if code != 0:
            where = sorted({doc for doc, _ in commands[(kind, target, sub)]} or {"?"})
            broken.append(f"`python {'-m ' if kind == 'module' else ''}{target}{' ' + sub if sub else ''} --help` "
                          f"exits {code} (named in {', '.join(where)}): {text.strip().splitlines()[-1:]}")
    assert not broken, "commands named in the docs that do not run:\n" + "\n".join(broken)


def test_every_named_flag_exists(helps):
    commands, texts = helps
    unknown = []
    for key, flags in commands.items():
        if key not in texts:
            continue
        code, text = texts[key]
        if code != 0:
            continue  # reported by the test above
        for doc, flag in sorted(flags):
            if flag == "--help" or re.search(re.escape(flag) + r"(?![\w-])", text):
                continue
            if flag.startswith("--no-") and re.search(r"--" + re.escape(flag[5:]) + r"(?![\w-])", text):
                continue
            unknown.append(f"{doc}: `{flag}` of `{key[1]}{' ' + key[2] if key[2] else ''}`")
    assert not unknown, "flags named in the docs that the command does not have:\n" + "\n".join(unknown)


# ---------------------------------------------------------------------------------------------
# 3. dotted names and ARCHITECTURE.md's functions

DOTTED = re.compile(r"(?<![\w.])(minihil(?:\.[A-Za-z_]\w*)+)")


def resolve(dotted: str):
    """Import the longest module prefix of `dotted`, then getattr the rest; raises if absent."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError as err:
            if err.name and not ".".join(parts[:cut]).startswith(err.name):
                raise  # a dependency is missing, not the named module
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


OPTIONAL = {"minihil.gym_adapter": "gymnasium", "minihil.spacemouse": "pyspacemouse", "minihil.ray_roles": "ray"}


def test_every_dotted_name_resolves():
    names = sorted({(doc, n.rstrip(".")) for doc, s in locations() for n in DOTTED.findall(s)})
    assert len(names) > 10
    missing = []
    for doc, name in names:
        if name.endswith((".py", ".c", ".h")):
            continue  # a file name, checked above
        try:
            resolve(name)
        except (ImportError, AttributeError) as err:
            if any(name.startswith(m) for m in OPTIONAL) and isinstance(err, ImportError):
                continue  # an optional extra that is not installed here
            missing.append(f"{doc}: `{name}` ({type(err).__name__}: {err})")
    assert not missing, "dotted names in the docs that do not exist:\n" + "\n".join(missing)


def architecture_functions():
    """(module, name) for `name(` spans in ARCHITECTURE.md's `## `minihil.X`` sections."""
    found, module = [], None
    for line in doc_text("ARCHITECTURE.md").splitlines():
        head = re.match(r"##+ `(minihil(?:\.\w+)+)`", line)
        if head:
            module = head.group(1)
            continue
        if line.startswith("## "):
            module = None
        if module:
            for s in re.findall(r"`([^`\n]+)`", line):
                call = re.match(r"([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)\(", s)
                if call:
                    found.append((module, call.group(1)))
    return sorted(set(found))


def minihil_modules() -> list:
    names = sorted(f[:-3] for f in os.listdir(os.path.join(ROOT, "minihil")) if f.endswith(".py") and f != "__main__.py")
    out = []
    for n in names:
        try:
            out.append(importlib.import_module("minihil." + n if n != "__init__" else "minihil"))
        except ImportError:
            pass  # an optional extra that is not installed here
    return out


def defined_in(module, name: str) -> bool:
    """`name` (or `obj.method`: its last part) is the module's attribute or a method of one of its classes."""
    last = name.split(".")[-1]
    if hasattr(module, name.split(".")[0]) and name.count(".") == 0:
        return True
    classes = [v for v in vars(module).values() if isinstance(v, type)]
    if any(hasattr(c, last) for c in classes) or hasattr(module, last):
        return True
    # a callback the docs show with its signature, e.g. Server's `on_batch(actor_id, seq, message)`
    for v in vars(module).values():
        if callable(v) and getattr(v, "__module__", None) == module.__name__:
            try:
                if last in inspect.signature(v).parameters:
                    return True
            except (TypeError, ValueError):
                pass
    return False


def test_architecture_functions_exist():
    pairs = architecture_functions()
    assert len(pairs) > 20, "ARCHITECTURE.md's module sections should name their functions"
    everywhere = minihil_modules()
    missing = []
    for module_name, name in pairs:
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            if any(module_name.startswith(m) for m in OPTIONAL):
                continue
            module = None
        # Named in its module's section, or (a class a section mentions, e.g. the pick_insert env
        # in env's) in another minihil module; a name found nowhere fails.
        if module is not None and defined_in(module, name):
            continue
        if any(defined_in(m, name) for m in everywhere):
            continue
        missing.append(f"ARCHITECTURE.md, section `{module_name}`: `{name}(...)`")
    assert not missing, "functions named in ARCHITECTURE.md that do not exist:\n" + "\n".join(missing)


# ---------------------------------------------------------------------------------------------
# 4. short names in every doc: `reward.load_classifier`, `Tensor._accum`, `impedance_wrench(...)`

# Calls the docs show that are not minihil's (the standard library's, named for what they do).
NOT_OURS = {"recv_bytes"}


def _namespace():
    mods = {m.__name__.split(".")[-1]: m for m in minihil_modules() if m.__name__ != "minihil"}
    classes = {}
    for m in mods.values():
        for k, v in vars(m).items():
            if isinstance(v, type) and getattr(v, "__module__", "").startswith("minihil"):
                classes.setdefault(k, v)
    sources = {}
    for n, m in mods.items():
        with open(m.__file__, encoding="utf-8") as f:
            sources[n] = f.read()
    return mods, classes, sources


def _attribute_exists(obj, attr, source):
    """obj.attr, or (obj a module used as an instance's name, e.g. `env.step`) a class of it has
    attr, or the source sets it on instances (`self.attr = ...`)."""
    if hasattr(obj, attr):
        return True
    if isinstance(obj, type):
        return bool(re.search(rf"\bself\.{re.escape(attr)}\s*(=|:)", source))
    classes = [v for v in vars(obj).values() if isinstance(v, type)]
    return any(hasattr(c, attr) for c in classes) or bool(re.search(rf"\bself\.{re.escape(attr)}\s*(=|:)", source))


def test_every_short_dotted_name_exists():
    """`module.name` (a minihil module by its short name) and `Class.attr` (a minihil class) in the
    README, ARCHITECTURE.md, the tutorials, the handouts and the guide."""
    mods, classes, sources = _namespace()
    checked, missing = 0, []
    for doc, s in locations():
        for name in re.findall(r"(?<![\w./-])([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+)(?![\w/-])", s):
            head, *rest = name.split(".")
            if re.search(r"\.(py|c|h|so|md|npz|json|csv|png|gif|txt)$", name):
                continue  # a file name, checked above
            if head in mods:
                obj, source = mods[head], sources[head]
            elif head in classes:
                obj = classes[head]
                source = sources.get(obj.__module__.split(".")[-1], "")
            else:
                continue
            checked += 1
            for attr in rest:
                if not _attribute_exists(obj, attr, source):
                    missing.append(f"{doc}: `{name}` (no {attr!r} in {getattr(obj, '__name__', obj)})")
                    break
                obj = getattr(obj, attr, None)
                if obj is None:
                    break  # an instance attribute: nothing further to walk
    assert checked > 50, f"the scan found only {checked} short dotted names"
    assert not missing, "names in the docs that do not exist:\n" + "\n".join(sorted(set(missing)))


def test_every_named_call_exists():
    """`name(...)` spans whose name is an identifier of ours (snake_case with an underscore, or a
    CapWords class) name something defined in minihil (a function, class, method or attribute)."""
    import builtins

    mods, classes, sources = _namespace()

    def known(name):
        if name in NOT_OURS or hasattr(builtins, name) or hasattr(np, name):
            return True
        if any(hasattr(m, name) for m in mods.values()) or any(hasattr(c, name) for c in classes.values()):
            return True
        return any(re.search(rf"\bdef {name}\b|\bself\.{name}\b|\b{name}=", s) for s in sources.values())

    calls = sorted({(doc, n) for doc, s in locations() for n in re.findall(r"(?<![\w.])([A-Za-z_]\w*)\(", s)
                    if "_" in n.strip("_") or n[:1].isupper()})
    assert len(calls) > 50, f"the scan found only {len(calls)} calls"
    missing = [f"{doc}: `{n}(...)`" for doc, n in calls if not known(n)]
    assert not missing, "calls named in the docs that minihil does not define:\n" + "\n".join(missing)
