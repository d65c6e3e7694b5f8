"""Course assignments (issue 16): student copies with stubs, graders and handouts.

The solutions are minihil's own code, marked in the source by comment lines::

    # BEGIN ASSIGNMENT rlpd-target
    q_next = np.min(next_q, axis=0)
    ...
    # END ASSIGNMENT rlpd-target

so a solution cannot drift from what the tests and the training runs use. Commands::

    python -m minihil.assignments list                      # the assignments, their regions, checks
    python -m minihil.assignments make OUT [--only NAME...]   # a student copy of the repository
    python -m minihil.assignments check [NAME...]             # grade (run inside a copy, or here)
    python -m minihil.assignments grade SUBMISSION [NAME...]  # (instructors) a submission's answers only

``make`` copies the repository (``git ls-files``; the package tree when it is not a git checkout),
replaces each selected region by a ``raise NotImplementedError("assignment NAME: ...")`` at the
region's indentation (the file still imports), plants the bug of a selected bug hunt (text
replacements of the copy, read from ``assignments/bughunts.json``), writes an empty answer sheet
for an experiment, a student README and a record of what was selected (``assignments/selected.json``).
It leaves out what would give answers away: the instructor guide (``assignments/README.md``), the
bug hunts' plants and the filled answer sheets.

``check`` grades the code that ``import minihil`` finds (run it from the copy's root, or after
``pip install -e .`` of the copy): each assignment's checks (``minihil/graders.py``, with the
case, expected and got, and the paper's equation in every message) and the repository's own tests
that exercise the region, in a Python process per assignment (``python -m minihil.graders``), then
a score. Exit code 0 only when everything selected passes. ``grade`` is the instructor's: it
carries a submission's answers (region bodies, answer sheets, a bug hunt's planted files) into a
fresh copy of this repository and checks that, so nothing else the student changed counts.

Layer 3 (a command): nothing in minihil imports this module.
"""
import argparse
import glob
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import minihil
from minihil import graders

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(minihil.__file__)))
BEGIN = re.compile(r"^(\s*)# BEGIN ASSIGNMENT ([a-z0-9][a-z0-9-]*)\s*$")
END = re.compile(r"^(\s*)# END ASSIGNMENT ([a-z0-9][a-z0-9-]*)\s*$")
SELECTED = os.path.join("assignments", "selected.json")   # written into a copy by make
GUIDE = os.path.join("assignments", "README.md")           # the instructor guide: never copied
PLANTS = os.path.join("assignments", "bughunts.json")       # the bug hunts' bugs: never copied
ANSWERS = os.path.join("assignments", "answers")           # filled answer sheets: never copied
SOURCE_EXTENSIONS = (".py", ".c", ".h")
GRADE_TIMEOUT_S = 300.0   # per assignment; every one grades in seconds (benchmarks/bench_teaching.py)
# Files whose text shows markers as examples, never regions: the command itself and its tests.
NOT_REGIONS = ("minihil/assignments.py", "minihil/graders.py")


def holds_regions(path):
    return path.endswith(SOURCE_EXTENSIONS) and not path.startswith("tests/") and path not in NOT_REGIONS


class AssignmentError(ValueError):
    """A bad command-line request or a broken marker; the message says what and where."""


# ===================================== regions in the source =====================================

def find_regions(text, path="<text>"):
    """The marked regions of one file: a list of (name, begin, end, indent) with begin/end the
    0-based line numbers of the BEGIN and END marker lines. Raises AssignmentError for a nested,
    unclosed, stray or mismatched marker, naming the file and line."""
    regions, open_ = [], None
    for i, line in enumerate(text.split("\n")):
        b, e = BEGIN.match(line), END.match(line)
        if b:
            if open_:
                raise AssignmentError(f"{path}:{i + 1}: BEGIN ASSIGNMENT {b.group(2)} inside the open region "
                                      f"{open_[0]} (line {open_[1] + 1}); regions do not nest")
            open_ = (b.group(2), i, b.group(1))
        elif e:
            if not open_ or e.group(2) != open_[0]:
                raise AssignmentError(f"{path}:{i + 1}: END ASSIGNMENT {e.group(2)} without its BEGIN"
                                      + (f" (the open region is {open_[0]})" if open_ else ""))
            regions.append((open_[0], open_[1], i, open_[2]))
            open_ = None
    if open_:
        raise AssignmentError(f"{path}:{open_[1] + 1}: BEGIN ASSIGNMENT {open_[0]} is never closed")
    return regions


def stub_regions(text, names, path="<text>"):
    """``text`` with the body of every region named in ``names`` replaced by one raise line.
    The markers stay, so the student writes between them."""
    lines = text.split("\n")
    for name, begin, end, indent in reversed(find_regions(text, path)):
        if name in names:
            a = graders.ASSIGNMENTS[name]
            message = f"assignment {name}: {a.stub}, see assignments/{name}.md"
            lines[begin + 1:end] = [f"{indent}raise NotImplementedError({message!r})"]
    return "\n".join(lines)


def load_plants(names, root=ROOT):
    """The text replacements that plant the selected bug hunts' bugs: {path: [(old, new), ...]}.
    They live in the instructor's ``assignments/bughunts.json``, which no copy holds, so a student
    cannot read the bug out of the copy's own files."""
    hunts = [n for n in names if graders.ASSIGNMENTS[n].kind == "bughunt"]
    if not hunts:
        return {}
    path = os.path.join(root, PLANTS)
    try:
        with open(path, encoding="utf-8") as f:
            plants = json.load(f)
    except FileNotFoundError:
        raise AssignmentError(f"make: {PLANTS} is missing: bug hunts are made from the instructor's "
                              f"repository, not from a student copy") from None
    except json.JSONDecodeError as err:
        raise AssignmentError(f"make: {PLANTS} is not valid JSON ({err})") from None
    patches = {}
    for n in hunts:
        pairs = plants.get(n)
        if not isinstance(pairs, dict) or not pairs or not all(
                isinstance(p, list) and all(isinstance(x, list) and len(x) == 2 and all(isinstance(s, str) for s in x)
                                            for x in p) for p in pairs.values()):
            raise AssignmentError(f"make: {PLANTS} has no plant for {n}: expected {{\"{n}\": {{path: [[old, new], ...]}}}}")
        for file, replacements in pairs.items():
            patches.setdefault(file, []).extend(tuple(x) for x in replacements)
    return patches


def apply_patch(text, patch, path):
    """Plant a bug hunt's bug: each (old, new) text pair must occur exactly once in ``text``."""
    for old, new in patch:
        if text.count(old) != 1:
            raise AssignmentError(f"{path}: the bug hunt's patch does not apply (its text occurs {text.count(old)} "
                                  f"times, expected once): the source changed or another selected assignment "
                                  f"stubs those lines; make the bug hunt in a copy of its own (--only NAME)")
        text = text.replace(old, new)
    return text


def source_files(root=ROOT):
    """The files a copy holds: ``git ls-files`` of the repository, or (not a git checkout) every
    file under the package and next to it except build outputs."""
    if os.path.exists(os.path.join(root, ".git")) and shutil.which("git"):
        done = subprocess.run(["git", "-C", root, "ls-files", "-z"], capture_output=True, text=True)
        if done.returncode == 0:
            return sorted(f for f in done.stdout.split("\0") if f and os.path.isfile(os.path.join(root, f)))
    skip = re.compile(r"(^|/)(__pycache__|\.git|build|runs|[^/]*\.egg-info)(/|$)|\.(so|pyc)$")
    out = []
    for base, dirs, files in os.walk(root):
        rel = os.path.relpath(base, root)
        dirs[:] = [d for d in dirs if not skip.search(os.path.normpath(os.path.join(rel, d)))]
        out += [p for p in (os.path.normpath(os.path.join(rel, f)) for f in files) if not skip.search(p)]
    return sorted(out)


def all_regions(root=ROOT):
    """{name: [(path, begin, end), ...]} over every source file of the repository."""
    found = {}
    for path in source_files(root):
        if holds_regions(path):
            with open(os.path.join(root, path), encoding="utf-8") as f:
                for name, begin, end, _ in find_regions(f.read(), path):
                    found.setdefault(name, []).append((path, begin + 1, end + 1))
    unknown = sorted(set(found) - set(graders.ASSIGNMENTS))
    if unknown:
        where = ", ".join(f"{found[n][0][0]}:{found[n][0][1]}" for n in unknown)
        raise AssignmentError(f"markers name unknown assignments {unknown} ({where}); "
                              f"known: {sorted(graders.ASSIGNMENTS)}")
    return found


def resolve(names):
    """Check command-line assignment names; None -> every assignment except the bug hunts."""
    if not names:
        return [n for n, a in graders.ASSIGNMENTS.items() if a.kind != "bughunt"]
    unknown = [n for n in names if n not in graders.ASSIGNMENTS]
    if unknown:
        raise AssignmentError(f"unknown assignment(s) {unknown}; `python -m minihil.assignments list` "
                              f"shows the {len(graders.ASSIGNMENTS)} known ones")
    return list(dict.fromkeys(names))


# ============================================ make ===============================================

def student_readme(names):
    rows = "\n".join(f"| `{n}` | {graders.ASSIGNMENTS[n].title} | `assignments/{n}.md` |" for n in names)
    return f"""# Your minihil assignments

Install this copy (a fresh virtual environment, Python 3.10+, a C compiler):

    pip install -e '.[test]'

Then, for each assignment below, read its handout, write your code between the
`# BEGIN ASSIGNMENT name` and `# END ASSIGNMENT name` lines that hold the `NotImplementedError`
(`grep -rn "BEGIN ASSIGNMENT" minihil` lists them), and grade it from this folder:

    python -m minihil.assignments check NAME

`python -m minihil.assignments check` grades them all and prints your score.

| assignment | what | handout |
|---|---|---|
{rows}
"""


def make(out, only=None, root=ROOT, log=print):
    """Write a student copy of the repository at ``out`` (a new or empty folder). Returns the
    selected names. Refuses (AssignmentError) before writing anything when the request is bad."""
    names = resolve(only)
    if os.path.exists(os.path.join(root, SELECTED)):
        raise AssignmentError(f"make: {root} is a student copy ({SELECTED}); make copies from the instructor's "
                              f"repository, whose solutions a copy no longer holds")
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise AssignmentError(f"make: {out} exists and is not an empty folder; give a new path")
    real_out, real_root = os.path.realpath(out), os.path.realpath(root)
    if real_out == real_root or real_out.startswith(real_root + os.sep):
        raise AssignmentError(f"make: {out} is inside the repository {root}; give a path outside it")
    regions = all_regions(root)
    for n in names:
        a = graders.ASSIGNMENTS[n]
        if a.kind != "bughunt" and n not in regions and not a.answer_sheet:
            raise AssignmentError(f"make: assignment {n} has no BEGIN/END ASSIGNMENT region in the source")
        if not os.path.exists(os.path.join(root, "assignments", f"{n}.md")):
            raise AssignmentError(f"make: the handout assignments/{n}.md of {n} is missing")
    patches = load_plants(names, root)
    # Build every stubbed and patched text first: a patch that does not apply writes nothing.
    texts = {}
    for path in source_files(root):
        if path.startswith(ANSWERS + "/") or path in (GUIDE, PLANTS):
            continue
        if path.endswith(SOURCE_EXTENSIONS) or path in patches:
            with open(os.path.join(root, path), encoding="utf-8") as f:
                text = f.read()
            if holds_regions(path):
                text = stub_regions(text, set(names), path)
            if path in patches:
                text = apply_patch(text, patches.pop(path), path)
            texts[path] = text
        else:
            texts[path] = None  # copied as bytes
    if patches:
        raise AssignmentError(f"make: bug-hunt patches name files that the repository does not hold: {sorted(patches)}")
    for n in names:
        if graders.ASSIGNMENTS[n].answer_sheet:
            texts[os.path.join(ANSWERS, f"{n}.md")] = graders.ASSIGNMENTS[n].answer_sheet
    texts[GUIDE] = student_readme(names)
    texts[SELECTED] = json.dumps({"assignments": names, "made_from": commit(root)}, indent=1) + "\n"
    existed = os.path.isdir(out)
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".minihil-make")
        open(probe, "w").close()
        os.remove(probe)
    except OSError as err:
        if not existed and os.path.isdir(out):
            shutil.rmtree(out, ignore_errors=True)
        raise AssignmentError(f"make: cannot write into {out} ({err.strerror or err}); give a folder you can create") from None
    for path, text in texts.items():
        dest = os.path.join(out, path)
        os.makedirs(os.path.dirname(dest) or ".", exist_ok=True)
        if text is None:
            shutil.copy2(os.path.join(root, path), dest)
        else:
            with open(dest, "w", encoding="utf-8") as f:
                f.write(text)
    log(f"wrote a student copy of {root} to {out}: {len(texts)} files, assignments {', '.join(names)}")
    log(f"next: cd {out} && pip install -e '.[test]' && python -m minihil.assignments check")
    return names


def commit(root):
    """The commit a copy is made from (with "+changes" when the working tree differs from it)."""
    if not shutil.which("git"):
        return None
    done = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True)
    if done.returncode != 0:
        return None
    dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return done.stdout.strip() + ("+changes" if dirty else "")


# ============================================ check ==============================================

def selected_here(root=ROOT):
    """The assignments a copy was made with (assignments/selected.json), else every assignment.
    Raises AssignmentError for a file that is not what make wrote."""
    path = os.path.join(root, SELECTED)
    if not os.path.exists(path):
        return list(graders.ASSIGNMENTS)
    expected = (f'expected {{"assignments": ["name", ...]}} as make wrote it; or name the assignments '
                f'on the command line (check NAME ..., grade SUBMISSION NAME ...)')
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise AssignmentError(f"{SELECTED} cannot be read ({err}); {expected}") from None
    names = data.get("assignments") if isinstance(data, dict) else None
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise AssignmentError(f"{SELECTED} lists no assignments ({str(data)[:80]}); {expected}")
    return resolve(names)


def grade_in_child(name, root, timeout=GRADE_TIMEOUT_S):
    """One assignment's outcomes [(ok, label, message)], graded by ``python -m minihil.graders`` in
    a fresh Python that imports the code at ``root``: a student's sys.exit, os._exit, crash or
    endless loop ends that process only, and is a failed assignment rather than a pass or a hang."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    with tempfile.TemporaryDirectory(prefix="minihil-grade-") as scratch:
        result = os.path.join(scratch, "result.json")
        sys.stdout.flush()
        # A session of its own, so that whatever the student's code starts is killed with it.
        child = subprocess.Popen([sys.executable, "-m", "minihil.graders", name, root, result], env=env, cwd=root,
                                 stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            code = child.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            code = None
        finally:
            try:
                os.killpg(child.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            child.wait()
        if code is None:
            return [(False, "grading", f"stopped after {timeout:g} s: the code did not finish (an endless loop?); "
                                       f"`--timeout S` allows longer")]
        try:
            with open(result, encoding="utf-8") as f:
                outcomes = json.load(f)
            if not (isinstance(outcomes, list) and outcomes and all(
                    isinstance(o, list) and len(o) == 3 and isinstance(o[0], bool) and all(isinstance(s, str) for s in o[1:])
                    for o in outcomes)):
                raise ValueError("not a list of [passed, label, message]")
        except FileNotFoundError:
            return [(False, "grading", f"the grading process ended (exit code {code}) before every check "
                                       f"had run: does the code call sys.exit or os._exit, or crash Python?")]
        except (OSError, UnicodeDecodeError, ValueError) as err:  # JSONDecodeError is a ValueError
            return [(False, "grading", f"the grading process's result file is damaged ({err}): was it written by "
                                       f"the code under test?")]
        return [tuple(o) for o in outcomes]


def check(names=None, root=ROOT, log=print, timeout=GRADE_TIMEOUT_S):
    """Grade the assignments ``names`` (default: the copy's selection) of the code at ``root``,
    each in a process of its own. Returns (passed, total, {name: (passed, total, seconds)})."""
    names = resolve(names) if names else selected_here(root)
    log(f"grading the code of {root}")
    results = {}
    for n in names:
        a = graders.ASSIGNMENTS[n]
        log(f"\n== {n}: {a.title} ({a.paper}) ==")
        t0 = time.perf_counter()
        outcomes = grade_in_child(n, root, timeout)
        said = set()
        for ok, label, message in outcomes:
            stub = re.search(r"(NotImplementedError: |not implemented yet: |its stub raised: )(assignment [\w-]+)", message)
            if stub and stub.group(2) in said:  # the stub's line once per assignment
                message = f"{message[:stub.start(1)]}{stub.group(1)}{stub.group(2)}: (its stub, as above)"
            elif stub:
                said.add(stub.group(2))
            log(f"  {'PASS' if ok else 'FAIL'}  {label}" + ("" if ok else "\n        " + message.replace("\n", "\n        ")))
        seconds = time.perf_counter() - t0
        good = sum(ok for ok, _, _ in outcomes)
        results[n] = (good, len(outcomes), seconds)
        verdict = "done" if good == len(outcomes) else f"see assignments/{n}.md"
        log(f"  {n}: {good}/{len(outcomes)} checks passed in {seconds:.1f} s ({verdict})")
    passed = sum(r[0] for r in results.values())
    total = sum(r[1] for r in results.values())
    complete = sum(r[0] == r[1] for r in results.values())
    log(f"\nscore: {complete}/{len(results)} assignments complete, {passed}/{total} checks passed "
        f"({100.0 * passed / max(total, 1):.0f}%)")
    return passed, total, results


# ============================================ grade ==============================================

SUBMITTED_FILE_LIMIT = 8 * 2**20   # bytes: a region's file or an answer sheet larger than this is refused


def submitted_text(submission, path):
    """The text of ``path`` in a submission, read only if it is a regular file of the submission
    itself: not a symlink (which could point at the instructor's solution or at /dev/zero), not a
    folder, pipe or device, not over SUBMITTED_FILE_LIMIT. Raises AssignmentError saying which."""
    full = os.path.join(submission, path)
    base = os.path.realpath(submission)
    part = submission
    for piece in path.split("/"):
        part = os.path.join(part, piece)
        if os.path.islink(part):
            raise AssignmentError(f"{path} is a symbolic link in the submission ({part} -> {os.readlink(part)}); "
                                  f"only the submission's own files are graded")
    if not os.path.exists(full):
        raise AssignmentError(f"{path} is missing from the submission")
    if not os.path.isfile(full) or not os.path.realpath(full).startswith(base + os.sep):
        raise AssignmentError(f"{path} in the submission is not a regular file")
    if os.path.getsize(full) > SUBMITTED_FILE_LIMIT:
        raise AssignmentError(f"{path} in the submission is {os.path.getsize(full):,} bytes; the limit is "
                              f"{SUBMITTED_FILE_LIMIT:,}")
    try:
        with open(full, encoding="utf-8") as f:
            return f.read()
    except (OSError, UnicodeDecodeError) as err:
        raise AssignmentError(f"{path} in the submission cannot be read as UTF-8 text ({err})") from None


def transplant(submission, copy, names, log=print, root=ROOT):
    """Carry a submission's answers into a fresh copy made from the instructor's repository: the
    bodies of the selected regions, an experiment's answer sheet, and for a bug hunt the minihil
    files its bug was planted in (each read by ``submitted_text``). No other file of the submission
    is used: not its tests, not its grader. Returns {name: problem} for answers that could not be
    taken (those assignments keep their stub, or their empty sheet, and fail)."""
    problems = {}
    by_file = {}
    for name, spans in all_regions(copy).items():
        if name in names:
            for path, _, _ in spans:
                by_file.setdefault(path, set()).add(name)
    for path, wanted in sorted(by_file.items()):
        try:
            theirs = submitted_text(submission, path)
            their_regions = find_regions(theirs, path)
        except AssignmentError as err:
            for n in wanted:
                problems[n] = str(err)
            continue
        with open(os.path.join(copy, path), encoding="utf-8") as f:
            ours = f.read()
        our_lines, their_lines = ours.split("\n"), theirs.split("\n")
        our_regions = find_regions(ours, path)
        pairs = []  # (our region, their region) of the same name, in order
        for name in sorted(wanted):
            mine = [r for r in our_regions if r[0] == name]
            them = [r for r in their_regions if r[0] == name]
            if len(mine) != len(them):
                problems[name] = (f"{path}: the submission has {len(them)} region(s) {name} where the assignment "
                                  f"has {len(mine)} (were its BEGIN/END lines removed or copied?)")
                continue
            pairs += zip(mine, them)
        for (_, begin, end, _), (_, their_begin, their_end, _) in sorted(pairs, key=lambda p: -p[0][1]):
            our_lines[begin + 1:end] = their_lines[their_begin + 1:their_end]  # bottom up: line numbers hold
        with open(os.path.join(copy, path), "w", encoding="utf-8") as f:
            f.write("\n".join(our_lines))
    for n in names:
        a = graders.ASSIGNMENTS[n]
        files = [os.path.join(ANSWERS, f"{n}.md")] if a.answer_sheet else []
        if a.kind == "bughunt":
            files += [p for p in sorted(load_plants([n], root)) if p.startswith("minihil/")]
        for path in files:
            try:
                text = submitted_text(submission, path)
            except AssignmentError as err:
                problems[n] = str(err)
                continue
            with open(os.path.join(copy, path), "w", encoding="utf-8") as f:
                f.write(text)
    for n, why in problems.items():
        log(f"note: {n}: {why}")
    return problems


def grade(submission, names=None, root=ROOT, log=print, timeout=GRADE_TIMEOUT_S):
    """Grade a student's submission as an instructor: a fresh copy of this repository with the
    same selection, the submission's answers carried in (``transplant``), then ``check`` there.
    What the student changed outside the regions (tests, grader, selected.json) cannot change
    the grade. Returns what ``check`` returns."""
    if not os.path.isdir(submission):
        raise AssignmentError(f"grade: {submission} is not a folder (expected a student copy made by make)")
    if names:
        names = resolve(names)
    elif not os.path.exists(os.path.join(submission, SELECTED)):
        raise AssignmentError(f"grade: {submission} has no {SELECTED}, so it is not a copy made by make; "
                              f"name the assignments to grade: grade SUBMISSION NAME ...")
    else:
        names = selected_here(submission)
        log(f"grade: the assignments {', '.join(names)} (the submission's {SELECTED}; name them to grade others)")
    with tempfile.TemporaryDirectory(prefix="minihil-submission-") as scratch:
        copy = os.path.join(scratch, "copy")
        make(copy, names, root=root, log=lambda *a: None)
        for so in glob.glob(os.path.join(root, "minihil", "*.so")):  # the built C modules, as installed here
            shutil.copy2(so, os.path.join(copy, "minihil"))
        transplant(submission, copy, names, log, root)
        log(f"grade: {submission}'s answers in a fresh copy of {root} at {copy}")
        return check(names, root=copy, log=log, timeout=timeout)


def list_assignments(root=ROOT, log=print):
    regions = all_regions(root)
    for n, a in graders.ASSIGNMENTS.items():
        where = ", ".join(f"{p}:{b}-{e}" for p, b, e in regions.get(n, []))
        if a.kind == "bughunt":
            where = f"a planted bug (the instructor's {PLANTS})"
        if a.answer_sheet:
            where += f"{', ' if where else ''}{ANSWERS}/{n}.md (answer sheet)"
        log(f"{n:22s} {a.kind:10s} {a.paper:38s} {len(a.checks)} checks + {len(a.tests)} tests; {where}")


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m minihil.assignments", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="the assignments, their regions in the source and their checks")
    p_make = sub.add_parser("make", help="write a student copy of the repository with the regions stubbed")
    p_make.add_argument("out", help="a new (or empty) folder outside the repository")
    p_make.add_argument("--only", nargs="+", metavar="NAME",
                        help="these assignments (default: all but the bug hunts, which need a copy of their own)")
    p_check = sub.add_parser("check", help="grade the assignments of this copy (or the named ones)")
    p_check.add_argument("names", nargs="*", metavar="NAME", help="assignments to grade (default: the copy's)")
    p_grade = sub.add_parser("grade", help="(instructors) grade a submitted copy: its answers only, in a fresh copy")
    p_grade.add_argument("submission", help="the student's folder (a copy made by make, with their answers)")
    p_grade.add_argument("names", nargs="*", metavar="NAME", help="assignments to grade (default: the submission's)")
    for p in (p_check, p_grade):
        p.add_argument("--timeout", type=float, default=GRADE_TIMEOUT_S, metavar="S",
                       help=f"seconds one assignment may take before it fails (default {GRADE_TIMEOUT_S:g})")
    args = parser.parse_args(argv)
    if args.command in ("check", "grade") and not (args.timeout > 0 and math.isfinite(args.timeout)):
        parser.error(f"--timeout must be a positive number of seconds, got {args.timeout}")
    try:
        if args.command == "list":
            list_assignments()
        elif args.command == "make":
            make(args.out, args.only)
        elif args.command == "check":
            passed, total, _ = check(args.names, timeout=args.timeout)
            return 0 if passed == total and total > 0 else 1
        else:
            passed, total, _ = grade(args.submission, args.names, timeout=args.timeout)
            return 0 if passed == total and total > 0 else 1
    except AssignmentError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # `list | head`: the reader left; not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
