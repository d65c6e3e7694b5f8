"""Course assignments (issue 16): student copies fail their grader with a clear message, the
solution passes, a stub breaks only its own assignment, the bug hunts fail the behaviour they
target, and make refuses what it cannot do.

The copies are made in tmp_path and graded in subprocesses (a copy is another minihil package).
They get the repository's compiled extensions copied in, instead of a build, to stay quick;
`test_a_copy_installs_with_the_readme_commands` does the real `pip install -e` and runs only with
MINIHIL_TEST_INSTALL=1 (it builds the extensions and fetches dependencies: minutes).
"""
import base64
import glob
import json
import os
import re
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from minihil import assignments, graders

ROOT = assignments.ROOT
NAMES = list(graders.ASSIGNMENTS)
CODE = [n for n in NAMES if graders.ASSIGNMENTS[n].kind != "bughunt"]
BUGHUNTS = [n for n in NAMES if graders.ASSIGNMENTS[n].kind == "bughunt"]
# Assignments whose whole grading takes about a second: the "another assignment still passes" check
# of each stubbed copy picks one of these (the others' repository tests train small agents).
CHEAP = ["tanh-gaussian", "symmetric-sampling", "intervention-routing", "se3-adjoint", "rlpd-target", "layernorm-backward"]
# In a student copy these tests would grade the stubs as "the solution": the copy is graded by
# `python -m minihil.assignments check` instead.
pytestmark = pytest.mark.skipif(os.path.exists(os.path.join(ROOT, assignments.SELECTED)),
                                reason="a student copy (assignments/selected.json): grade it with the assignments command")


def make_copy(out, only=None):
    assignments.make(str(out), only, log=lambda *a: None)
    for so in glob.glob(os.path.join(ROOT, "minihil", "*.so")):
        shutil.copy2(so, os.path.join(out, "minihil"))
    return out


def grade(where, *names):
    env = dict(os.environ, PYTHONPATH=str(where))
    env.pop("DISPLAY", None)
    done = subprocess.run([sys.executable, "-m", "minihil.assignments", "check", *names], cwd=where, env=env,
                          capture_output=True, text=True, timeout=300)
    return done.returncode, done.stdout + done.stderr


def sections(output):
    """{assignment: (passed, total, its lines)} from check's output."""
    out = {}
    for block in re.split(r"\n== ", output)[1:]:
        name = block.split(":", 1)[0]
        m = re.search(rf"  {re.escape(name)}: (\d+)/(\d+) checks passed", block)
        out[name] = (int(m.group(1)), int(m.group(2)), block) if m else (0, -1, block)
    return out


def other_for(name):
    """A cheap assignment whose checks do not run `name`'s code: its check must still pass."""
    pool = [o for o in CHEAP if o != name and name not in graders.ASSIGNMENTS[o].needs]
    return pool[NAMES.index(name) % len(pool)]


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    """Every grading this module needs, two subprocesses at a time: the solution (the repository),
    one copy per assignment (--only NAME: its own check and another's), and the default copy."""
    jobs = {"solution": (ROOT, NAMES)}
    for n in NAMES:
        copy = make_copy(tmp_path_factory.mktemp(n) / "copy", [n])
        jobs[n] = (copy, [n] + ([] if n in BUGHUNTS else [other_for(n)]))
    jobs["all"] = (make_copy(tmp_path_factory.mktemp("all") / "copy"), [])
    with ThreadPoolExecutor(2) as pool:
        results = dict(zip(jobs, pool.map(lambda j: grade(j[0], *j[1]), jobs.values())))
    return jobs, results


def test_there_are_enough_assignments_over_enough_of_the_paper():
    assert len(NAMES) >= 10 and len(BUGHUNTS) >= 2
    # the paper's equations and laws: distinct laws that cite HIL-SERL (matmul and LayerNorm are the
    # engine's; the two bug hunts repeat laws the code assignments teach)
    laws = {graders.ASSIGNMENTS[n].law.split(":")[0] for n in CODE if "HIL-SERL" in graders.ASSIGNMENTS[n].law}
    assert len(laws) >= 8, sorted(laws)
    regions = assignments.all_regions()
    assert set(regions) == set(CODE), "every code assignment has a region in the source, and only they do"
    for n in NAMES:
        assert os.path.exists(os.path.join(ROOT, "assignments", f"{n}.md")), f"handout of {n} missing"


@pytest.mark.parametrize("name", NAMES)
def test_the_handout_says_what_a_right_answer_prints(name):
    with open(os.path.join(ROOT, "assignments", f"{name}.md"), encoding="utf-8") as f:
        text = f.read()
    for part in ("## What to", "## Hints", "## Checking", "python -m minihil.assignments"):
        assert part in text, f"assignments/{name}.md has no {part!r}"
    right = re.findall(r"(?:Right: `|`[\w-]+: )(\d+)/(\d+)\s+checks\s+passed`", text)
    a = graders.ASSIGNMENTS[name]
    n = len(a.checks) + len(a.tests)
    assert right == [(str(n), str(n))], f"assignments/{name}.md should say Right: `{n}/{n} checks passed`, says {right}"


def test_the_solution_passes_every_check(graded):
    _, results = graded
    code, output = results["solution"]
    found = sections(output)
    assert set(found) == set(NAMES), output[-2000:]
    failed = {n: s[2] for n, s in found.items() if s[0] != s[1]}
    assert not failed, "the repository's own code fails its graders:\n" + "\n".join(failed.values())
    assert code == 0 and f"score: {len(NAMES)}/{len(NAMES)} assignments complete" in output


@pytest.mark.parametrize("name", CODE)
def test_a_stub_fails_its_grader_clearly_and_breaks_nothing_else(graded, name):
    jobs, results = graded
    code, output = results[name]
    found = sections(output)
    passed, total, block = found[name]
    assert code == 1 and total > 0 and passed < total, output[-2000:]
    assert f"not implemented yet: assignment {name}:" in block and f"assignments/{name}.md" in block, block
    other = jobs[name][1][1]
    assert found[other][0] == found[other][1], f"stubbing {name} broke {other}:\n{found[other][2]}"


def test_a_stubbed_copy_passes_the_repository_tests_its_stub_does_not_reach(graded):
    """Beyond the graders: in each one-assignment copy, a test file that does not go through the
    stubbed region passes as it does here (the frames' tests; the buffers' for se3-adjoint's copy)."""
    jobs, _ = graded

    def run(name):
        tests = "tests/test_buffers.py" if name == "se3-adjoint" else "tests/test_se3.py"
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", tests], cwd=jobs[name][0],
                              env=dict(os.environ, PYTHONPATH=str(jobs[name][0])), capture_output=True, text=True, timeout=300)
        return name, tests, done

    with ThreadPoolExecutor(2) as pool:
        for name, tests, done in pool.map(run, CODE):
            assert done.returncode == 0 and " passed" in done.stdout, f"{name}'s copy fails {tests}:\n{done.stdout[-1500:]}"


def test_every_stub_keeps_its_file_importable(graded):
    """In the copy with every stub, each assignment fails by its own stub and every module imports."""
    jobs, results = graded
    code, output = results["all"]
    found = sections(output)
    assert set(found) == set(CODE), output[-1500:]
    for n in CODE:
        passed, total, block = found[n]
        assert passed < total and f"assignment {n}:" in block, block
    copy = jobs["all"][0]
    modules = sorted(os.path.basename(p)[:-3] for p in glob.glob(os.path.join(copy, "minihil", "*.py")))
    modules = [m for m in modules if m not in ("__init__", "gym_adapter", "spacemouse", "ray_roles", "__main__")
               and not m.startswith("_build")]
    done = subprocess.run([sys.executable, "-c", "import importlib, sys\nfor m in sys.argv[1:]: importlib.import_module('minihil.' + m)",
                           *modules], cwd=copy, env=dict(os.environ, PYTHONPATH=str(copy)), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("name,symptom", [("bughunt-ensemble", "critics 1-3 moved by"),
                                          ("bughunt-adjoint", "the twist matrix of Ad_T V")])
def test_a_bug_hunt_copy_fails_the_behaviour_it_targets(graded, name, symptom):
    jobs, results = graded
    code, output = results[name]
    passed, total, block = sections(output)[name]
    assert code == 1 and passed < total and symptom in block, block
    assert "not implemented" not in block  # a bug, not a stub


def test_the_copy_holds_no_answers(graded):
    jobs, _ = graded
    copy = jobs["all"][0]
    with open(os.path.join(copy, "assignments", "README.md")) as f:
        assert "Answers to the tutorials' questions" not in f.read()  # the instructor guide is left out
    with open(os.path.join(copy, "assignments", "answers", "reward-threshold.md")) as f:
        sheet = f.read()
    assert "chosen_threshold = ?" in sheet and "## Explanation" in sheet
    with open(os.path.join(copy, "minihil", "se3.py")) as f:
        assert "Ad[:3, 3:] = skew(p) @ R" not in f.read()  # the solution lines are gone
    for own in ("assignments.py", "graders.py"):  # their docstrings show markers; they are not regions
        with open(os.path.join(copy, "minihil", own)) as f, open(os.path.join(ROOT, "minihil", own)) as g:
            assert f.read() == g.read(), f"make changed minihil/{own}"


@pytest.mark.parametrize("name", BUGHUNTS)
def test_a_bug_hunt_copy_does_not_spell_out_its_bug(graded, name):
    """The plants stay with the instructor, and the copy's own text does not name the bug either."""
    jobs, _ = graded
    copy = jobs[name][0]
    assert not os.path.exists(os.path.join(copy, assignments.PLANTS)), "the bug hunts' plants were copied"
    with open(os.path.join(ROOT, assignments.PLANTS), encoding="utf-8") as f:
        plants = json.load(f)[name]
    for path, pairs in plants.items():
        with open(os.path.join(copy, path), encoding="utf-8") as f:
            text = f.read()
        for old, new in pairs:
            assert old not in text and (not new or new in text), f"{path}: the plant {new!r} is not in place"
    every_file = "".join(open(os.path.join(d, f), encoding="utf-8", errors="replace").read()
                         for d, _, files in os.walk(copy) for f in files if f.endswith((".py", ".md", ".json")))
    for path, pairs in plants.items():
        for old, new in pairs:
            if "bug" in old.lower() or "secretly" in old.lower():  # a sentence that names the bug
                assert old not in every_file, f"the copy still says: {old!r}"
    for planted in (new for pairs in plants.values() for _, new in pairs if new.strip()):
        assert every_file.count(planted) == 1, f"the bug {planted!r} appears outside its file (e.g. in the grader)"
        assert base64.b64encode(planted.encode()).decode() not in every_file, f"the bug {planted!r} is in the copy, base64"


def test_make_refuses_what_it_cannot_do(tmp_path):
    with pytest.raises(assignments.AssignmentError, match="unknown assignment"):
        assignments.make(str(tmp_path / "a"), ["no-such-thing"], log=lambda *a: None)
    with pytest.raises(assignments.AssignmentError, match="patch does not apply"):
        assignments.make(str(tmp_path / "b"), ["se3-adjoint", "bughunt-adjoint"], log=lambda *a: None)
    assert not os.path.exists(tmp_path / "b"), "a refused make must write nothing"
    student = make_copy(tmp_path / "student", ["matmul-backward"])  # a student copy makes no copies
    with pytest.raises(assignments.AssignmentError, match="is a student copy"):
        assignments.make(str(tmp_path / "c"), ["se3-adjoint"], root=str(student), log=lambda *a: None)
    os.remove(os.path.join(student, assignments.SELECTED))  # even unmarked, it has no plants
    with pytest.raises(assignments.AssignmentError, match="bughunts.json is missing"):
        assignments.make(str(tmp_path / "c"), ["bughunt-adjoint"], root=str(student), log=lambda *a: None)
    assert not os.path.exists(tmp_path / "c")
    (tmp_path / "afile").write_text("x")
    for bad in (tmp_path / "afile" / "sub", "/proc/minihil-no-such/copy"):
        with pytest.raises(assignments.AssignmentError, match="cannot write into|not an empty folder"):
            assignments.make(str(bad), ["impedance"], log=lambda *a: None)
    link = tmp_path / "link"
    link.symlink_to(ROOT)
    with pytest.raises(assignments.AssignmentError, match="inside the repository"):
        assignments.make(str(link / "student_copy_test"), ["impedance"], log=lambda *a: None)
    assert not os.path.exists(os.path.join(ROOT, "student_copy_test"))
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "keep.txt").write_text("mine")
    with pytest.raises(assignments.AssignmentError, match="not an empty folder"):
        assignments.make(str(tmp_path / "c"), ["impedance"], log=lambda *a: None)
    with pytest.raises(assignments.AssignmentError, match="inside the repository"):
        assignments.make(os.path.join(ROOT, "student_copy_test"), ["impedance"], log=lambda *a: None)


def test_markers_are_checked_and_stubs_compile():
    with pytest.raises(assignments.AssignmentError, match="never closed"):
        assignments.find_regions("x = 1\n# BEGIN ASSIGNMENT impedance\ny = 2\n", "f.py")
    with pytest.raises(assignments.AssignmentError, match="do not nest"):
        assignments.find_regions("# BEGIN ASSIGNMENT a\n# BEGIN ASSIGNMENT b\n", "f.py")
    with pytest.raises(assignments.AssignmentError, match="without its BEGIN"):
        assignments.find_regions("# END ASSIGNMENT a\n", "f.py")
    for path in {p for spans in assignments.all_regions().values() for p, _, _ in spans}:
        with open(os.path.join(ROOT, path)) as f:
            text = f.read()
        stubbed = assignments.stub_regions(text, set(NAMES), path)
        compile(stubbed, path, "exec")  # still valid Python
        kept = [l for l in text.split("\n") if l.strip().startswith("# ")]
        assert all(l in stubbed.split("\n") for l in kept if "ASSIGNMENT" in l), "the markers stay in the copy"


def test_a_wrong_answer_gets_expected_and_got(tmp_path):
    """A student's wrong target (no mask) is told which case, what was expected and what it got."""
    copy = make_copy(tmp_path / "copy", ["rlpd-target"])
    path = os.path.join(copy, "minihil", "rlpd.py")
    with open(path) as f:
        text = f.read()
    solution = ("    return np.sort(rng.choice(num_qs, size=num_min_qs, replace=False))\n",
                "    return (reward + gamma * np.min(next_q, axis=0)).astype(np.float32)\n")
    parts = re.split(r"(    raise NotImplementedError\(.*\)\n)", text)
    stubs = [i for i, p in enumerate(parts) if p.startswith("    raise NotImplementedError")]
    for i, line in zip(stubs, solution):
        parts[i] = line
    with open(path, "w") as f:
        f.write("".join(parts))
    code, output = grade(copy, "rlpd-target")
    block = sections(output)["rlpd-target"][2]
    assert code == 1 and "row 0 terminated (mask 0)" in block and "expected 1, got" in block and "Eq. (1)" in block, block


@pytest.mark.parametrize("name", NAMES)
def test_every_failure_message_names_the_equation(name):
    """A check whose own message leaves the law out (or a crash in the student's code) still ends
    with the assignment's equation."""
    a = graders.ASSIGNMENTS[name]
    assert a.law, f"{name} has no law to show"

    def terse():
        raise graders.Fail("case 3: expected 1, got 2")

    def crash():
        return {}["no such key"]

    for fn in (terse, crash):
        ok, _, message = graders.run_check(fn, name, a.law)
        assert not ok and message.endswith(a.law), message
    ok, _, message = graders.run_check(lambda: graders.expect(False, f"case 4: wrong\n{a.law}"), name, a.law)
    assert message.count(a.law.split("\n")[0]) == 1, "the law is shown twice"


def _put(copy, path, name, body):
    """Write ``body`` (lines at the region's indentation) into region ``name`` of ``path``."""
    full = os.path.join(copy, path)
    with open(full) as f:
        text = f.read()
    (_, begin, end, indent), = [r for r in assignments.find_regions(text, path) if r[0] == name]
    lines = text.split("\n")
    lines[begin + 1:end] = [indent + line for line in body]
    with open(full, "w") as f:
        f.write("\n".join(lines))


@pytest.mark.parametrize("body,said", [(["import sys", "sys.exit(0)"], "sys.exit(0)"),
                                       (["import os", "os._exit(0)"], "exit code 0"),
                                       (["while True:", "    pass"], "stopped after 3 s")])
def test_code_that_exits_or_hangs_fails_its_assignment_and_the_grading_goes_on(tmp_path, body, said):
    copy = make_copy(tmp_path / "copy", ["se3-adjoint", "intervention-routing"])
    _put(copy, "minihil/se3.py", "se3-adjoint", body)
    _put(copy, "minihil/hil.py", "intervention-routing", ['return ("demo", "rl") if intervened else ("rl",)'])
    env = dict(os.environ, PYTHONPATH=str(copy))
    done = subprocess.run([sys.executable, "-m", "minihil.assignments", "check", "--timeout", "3"], cwd=copy, env=env,
                          capture_output=True, text=True, timeout=120)
    out = sections(done.stdout)
    assert done.returncode == 1 and said in out["se3-adjoint"][2] and out["se3-adjoint"][0] < out["se3-adjoint"][1], done.stdout
    assert out["intervention-routing"][0] == out["intervention-routing"][1] == 5, "the next assignment was not graded"


def test_a_damaged_selection_is_refused_clearly(tmp_path):
    copy = make_copy(tmp_path / "copy", ["se3-adjoint"])
    env = dict(os.environ, PYTHONPATH=str(copy))
    for text in ("not json", "[1, 2]", '{"assignments": []}', '{"assignments": ["nope"]}'):
        with open(os.path.join(copy, assignments.SELECTED), "w") as f:
            f.write(text)
        done = subprocess.run([sys.executable, "-m", "minihil.assignments", "check"], cwd=copy, env=env,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and "Traceback" not in done.stderr, (text, done.stderr)
        assert "selected.json" in done.stderr or "unknown assignment" in done.stderr, (text, done.stderr)


def test_an_answer_sheet_of_nan_or_repeated_answers_fails(tmp_path):
    sheet = os.path.join(tmp_path, "assignments", "answers", "reward-threshold.md")
    os.makedirs(os.path.dirname(sheet))
    numbers = {k: "nan" if k.startswith("fp") else "1" for k in graders.SHEET_KEYS}
    for text, said in (("\n".join(f"{k} = {v}" for k, v in numbers.items()), "finite"),
                       ("\n".join(f"{k} = 1" for k in graders.SHEET_KEYS) + "\nsuccesses = 2\n", "more than once"),
                       ("\n".join(f"{k} = 1" for k in graders.SHEET_KEYS if k != "successes")
                        + "\n## Explanation\nsuccesses = 9\n", "fill in successes")):
        with open(sheet, "w") as f:
            f.write(text)
        with pytest.raises(graders.Fail, match=said):
            graders.read_sheet(str(tmp_path))


def test_grade_uses_only_the_submissions_answers(tmp_path):
    """A submission that fakes its grader, its tests and its selection is graded on its regions alone."""
    sub = make_copy(tmp_path / "sub", ["se3-adjoint", "intervention-routing"])
    with open(os.path.join(ROOT, "minihil", "se3.py")) as f:
        solution = f.read()
    (_, begin, end, _), = [r for r in assignments.find_regions(solution) if r[0] == "se3-adjoint"]
    body = solution.split("\n")[begin + 1:end]
    _put(sub, "minihil/se3.py", "se3-adjoint", [line.strip() and line[4:] or line for line in body])
    with open(os.path.join(sub, "minihil", "graders.py"), "a") as f:
        f.write("\nrun_check = lambda fn, name, law='': (True, 'faked', '')\nrun_tests = lambda *a, **k: []\n")
    with open(os.path.join(sub, "tests", "conftest.py"), "a") as f:
        f.write("\nimport pytest\n@pytest.hookimpl(hookwrapper=True)\ndef pytest_runtest_makereport(item, call):\n"
                "    out = yield\n    out.get_result().outcome = 'passed'\n")
    with open(os.path.join(sub, assignments.SELECTED), "w") as f:
        f.write('{"assignments": ["se3-adjoint"]}')
    lines = []
    passed, total, results = assignments.grade(str(sub), ["se3-adjoint", "intervention-routing"], log=lines.append)
    assert results["se3-adjoint"][:2] == (6, 6), "\n".join(lines)
    assert results["intervention-routing"][0] == 0, "the faked grader or tests counted"
    with pytest.raises(assignments.AssignmentError, match="not a folder"):
        assignments.grade(str(tmp_path / "nothing"), log=lines.append)
    os.makedirs(tmp_path / "empty")
    with pytest.raises(assignments.AssignmentError, match="not a copy made by make"):
        assignments.grade(str(tmp_path / "empty"), log=lines.append)


def test_grade_takes_no_file_through_a_link_or_of_the_wrong_kind(tmp_path):
    """A submission whose region file links to the instructor's solution, or whose answer sheet is
    a folder or links to /dev/zero, is graded as unanswered, with a note and no traceback."""
    sub = make_copy(tmp_path / "sub", ["se3-adjoint", "reward-threshold"])
    os.remove(os.path.join(sub, "minihil", "se3.py"))
    os.symlink(os.path.join(ROOT, "minihil", "se3.py"), os.path.join(sub, "minihil", "se3.py"))
    sheet = os.path.join(sub, "assignments", "answers", "reward-threshold.md")
    for kind in ("link", "folder"):
        os.remove(sheet) if os.path.lexists(sheet) and not os.path.isdir(sheet) else shutil.rmtree(sheet, ignore_errors=True)
        os.symlink("/dev/zero", sheet) if kind == "link" else os.makedirs(sheet)
        lines = []
        passed, total, results = assignments.grade(str(sub), ["se3-adjoint", "reward-threshold"], log=lines.append)
        notes = "\n".join(line for line in lines if line.startswith("note:"))
        assert results["se3-adjoint"][0] < results["se3-adjoint"][1], "a link to the solution was graded"
        said = "is a symbolic link" if kind == "link" else "in the submission is not a regular file"
        assert "se3-adjoint: minihil/se3.py is a symbolic link" in notes, notes
        assert f"reward-threshold: assignments/answers/reward-threshold.md {said}" in notes, notes
        assert results["reward-threshold"][0] < results["reward-threshold"][1]


def test_a_damaged_result_file_or_a_leftover_process_is_handled(tmp_path):
    copy = make_copy(tmp_path / "copy", ["se3-adjoint"])
    _put(copy, "minihil/se3.py", "se3-adjoint", ["import os, sys", "open(sys.argv[3], 'w').write('garbage')", "os._exit(0)"])
    outcomes = assignments.grade_in_child("se3-adjoint", str(copy), timeout=60)
    assert len(outcomes) == 1 and not outcomes[0][0] and "damaged" in outcomes[0][2], outcomes
    marker, late = tmp_path / "still-running", tmp_path / "late.py"
    late.write_text(f"import time\ntime.sleep(2)\nopen({str(marker)!r}, 'w').close()\n")
    _put(copy, "minihil/se3.py", "se3-adjoint",
         ["import subprocess, sys", f"subprocess.Popen([sys.executable, {str(late)!r}])", "while True:", "    pass"])
    outcomes = assignments.grade_in_child("se3-adjoint", str(copy), timeout=1)
    assert "stopped after 1 s" in outcomes[0][2], outcomes
    time.sleep(3)
    assert not os.path.exists(marker), "a process the student's code started outlived the grading"


@pytest.mark.skipif(os.environ.get("MINIHIL_TEST_INSTALL") != "1",
                    reason="builds the extensions and fetches dependencies in a fresh venv (minutes); "
                           "set MINIHIL_TEST_INSTALL=1 to run it")
def test_a_copy_installs_with_the_readme_commands(tmp_path):
    copy = tmp_path / "copy"
    assignments.make(str(copy), ["se3-adjoint"], log=lambda *a: None)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = str(venv / "bin" / "python")
    done = subprocess.run([py, "-m", "pip", "install", "-q", "-e", ".[test]"], cwd=copy, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    done = subprocess.run([py, "-m", "minihil.assignments", "check", "se3-adjoint", "impedance"], cwd=tmp_path,
                          capture_output=True, text=True)
    assert "grading the code of " + str(copy) in done.stdout
    found = sections(done.stdout)
    assert found["impedance"][0] == found["impedance"][1], done.stdout[-2000:]
    assert found["se3-adjoint"][0] < found["se3-adjoint"][1] and "not implemented yet: assignment se3-adjoint" in done.stdout


def test_nothing_in_minihil_imports_the_assignment_command():
    """assignments.py and graders.py are layer 3 commands: the package must not depend on them."""
    offenders = []
    for path in glob.glob(os.path.join(ROOT, "minihil", "*.py")):
        if os.path.basename(path) in ("assignments.py", "graders.py"):
            continue
        with open(path) as f:
            if re.search(r"^\s*(from minihil(\.| import .*)(assignments|graders)|import minihil\.(assignments|graders))",
                         f.read(), flags=re.M):
                offenders.append(os.path.basename(path))
    assert not offenders, f"modules importing the assignments command: {offenders}"
