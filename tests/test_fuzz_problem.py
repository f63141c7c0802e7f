"""Fuzzing the problem loader: any file is a Problem or a ProblemError, never a traceback.

Starts from the real ``problems/*.toml`` parsed to dicts, mutates them (keys deleted,
added and renamed, values replaced by values of other types, NaN, inf, negatives, huge
numbers, empty strings and nested garbage, arrays truncated), writes them back as TOML
and checks what ``dualservo check`` does with them (:func:`dualservo.pipeline.check_problem`:
load, build, draw the disturbances). Mutates every number of every problem, its
``extends`` resolved, into values that pass the schema's types but may break a derived
quantity (0, -1, 1e308, 1e-308, huge and negative integers, NaN-like strings, random
floats). Also corrupts the files' bytes. And checks the CLI's error lines on a few bad
files, in a subprocess so that a traceback would show.
"""

import datetime
import math
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import tomli_w
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from dualservo.build import build
from dualservo.pipeline import check_problem
from dualservo.problem import Problem, ProblemError, load_problem, read_problem_data

ROOT = Path(__file__).resolve().parents[1]
PROBLEM_FILES = sorted((ROOT / "problems").glob("*.toml"))
# DUALSERVO_FUZZ_EXAMPLES=5000 for a longer hunt than the suite's
FUZZ = settings(
    max_examples=int(os.environ.get("DUALSERVO_FUZZ_EXAMPLES", "200")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def _source(path: Path) -> dict:
    """A problem file as a dict, its ``extends`` and its candidates' controller files made
    absolute so the copy still finds its base and its data."""
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    if isinstance(data.get("extends"), str):
        data["extends"] = str((path.parent / data["extends"]).resolve())
    for cand in data.get("candidates", []):
        for key in ("vcm_controller", "pzt_controller"):
            given = cand.get(key)
            if isinstance(given, dict) and isinstance(given.get("file"), str):
                given["file"] = str((path.parent / given["file"]).resolve())
    return data


SOURCES = {p.name: _source(p) for p in PROBLEM_FILES}
RESOLVED = {p.name: read_problem_data(p) for p in PROBLEM_FILES}


def check_file(path: Path) -> Problem | None:
    """What ``dualservo check`` does with one file; None when it reports bad input.

    Any exception other than :class:`ProblemError` escapes and fails the test, as it
    would print a traceback from the command line.
    """
    try:
        return check_problem(path).problem
    except ProblemError as exc:
        assert exc.errors, "ProblemError with no (key, reason) pairs"
        lines = exc.lines()
        assert len(lines) == len(exc.errors)
        for (key, reason), line in zip(exc.errors, lines, strict=True):
            assert key.strip() and reason.strip(), f"empty key or reason in {line!r}"
            assert "\n" not in line and "\r" not in line, (
                f"an error line that breaks in two: {line!r}"
            )
            assert line.startswith(f"error: {path}: "), line
        return None


# --- values of every kind TOML can hold -----------------------------------------------------

_scalars = st.one_of(
    st.booleans(),
    st.integers(),
    st.sampled_from([0, -1, 1, 2**63 - 1, -(2**63), 10**30]),
    st.floats(),  # NaN, +-inf, subnormals, huge
    st.sampled_from([0.0, -0.0, -1.0, 1e308, 5e-324, float("nan"), float("inf"), -float("inf")]),
    st.text(max_size=20),
    st.sampled_from(["", " ", "a" * 5000, "\x00", "\n", "../", "/", "problems", "é"]),
    st.dates(),
    st.datetimes(timezones=st.none() | st.just(datetime.UTC)),
    st.times(),
)
_garbage = st.recursive(
    _scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
_key = st.one_of(
    st.sampled_from(
        ["gian", "extends", "schema", "freq_hz", "modes", "validation", "", " ", "a.b", "\n"]
    ),
    st.text(max_size=12),
)


def _paths(node, prefix=()):
    """Every (container, key) pair in a parsed TOML document, the root included."""
    yield prefix
    items = (
        node.items()
        if isinstance(node, dict)
        else enumerate(node)
        if isinstance(node, list)
        else ()
    )
    for k, v in items:
        yield from _paths(v, prefix + (k,))


def _at(doc, path):
    for k in path:
        doc = doc[k]
    return doc


@st.composite
def mutated_problem(draw) -> dict:
    name = draw(st.sampled_from(sorted(SOURCES)))
    doc = tomllib.loads(tomli_w.dumps(SOURCES[name]))  # a deep copy
    for _ in range(draw(st.integers(1, 4))):
        paths = list(_paths(doc))
        path = draw(st.sampled_from(paths))
        parent_path, last = path[:-1], (path[-1] if path else None)
        node = _at(doc, path)
        op = draw(st.sampled_from(["delete", "add", "replace", "rename", "truncate"]))
        if op == "add" and isinstance(node, dict):
            node[draw(_key)] = draw(_garbage)
        elif op == "add" and isinstance(node, list):
            node.append(draw(_garbage))
        elif op == "truncate" and isinstance(node, list):
            del node[draw(st.integers(0, len(node))) :]
        elif not path:
            continue  # the root can only grow
        elif op == "delete":
            del _at(doc, parent_path)[last]
        elif op == "rename" and isinstance(last, str):
            parent = _at(doc, parent_path)
            new = draw(_key)
            parent[new] = parent.pop(last)
        else:
            _at(doc, parent_path)[last] = draw(_garbage)
    return doc


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def test_the_real_problems_pass_check(workdir):
    for name, data in SOURCES.items():
        p = workdir / name
        p.write_text(tomli_w.dumps(data), encoding="utf-8")
        assert check_file(p) is not None, f"{name} written back as TOML no longer loads"


@FUZZ
@given(doc=mutated_problem())
@example(doc=SOURCES["seed_reproduction.toml"] | {"extends": "a" * 5000})
@example(doc=SOURCES["seed_reproduction.toml"] | {"extends": "x\x00y"})
@example(
    doc=SOURCES["seed_reproduction.toml"] | {"timing": {"sectors": 220, "sample_time_s": 5e-324}}
)
@example(doc=SOURCES["seed_reproduction.toml"] | {"timing": {"rpm": 1e308, "sectors": 10**6}})
@example(doc=SOURCES["seed_reproduction.toml"] | {"bad\nkey": 1})
def test_mutated_problem_is_a_problem_or_a_problem_error(workdir, doc):
    p = workdir / "mutated.toml"
    p.write_text(tomli_w.dumps(doc), encoding="utf-8")
    check_file(p)


# --- numbers that pass the schema's types but may break a derived quantity --------------

_bad_numbers = st.one_of(
    st.sampled_from([0, -1, 0.0, -1.0, 1e308, -1e308, 1e-308, 5e-324, 2**63 - 1, -(2**63), 10**30, 10**12]),
    st.sampled_from(["nan", "inf", "-inf", "NaN", "1e308", "0x10", ""]),  # NaN-like strings
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=False, allow_infinity=False),
    st.floats(min_value=-1e4, max_value=1e4, allow_nan=False),
)


def _numeric_paths(doc) -> list[tuple]:
    return [
        p for p in _paths(doc) if isinstance(_at(doc, p), int | float) and not isinstance(_at(doc, p), bool)
    ]


NUMERIC_PATHS = {name: _numeric_paths(doc) for name, doc in RESOLVED.items()}


@st.composite
def numeric_mutant(draw) -> dict:
    """A bundled problem, ``extends`` resolved, with one to three of its numbers replaced."""
    name = draw(st.sampled_from(sorted(RESOLVED)))
    doc = tomllib.loads(tomli_w.dumps(RESOLVED[name]))  # a deep copy
    for path in draw(st.lists(st.sampled_from(NUMERIC_PATHS[name]), min_size=1, max_size=3, unique=True)):
        _at(doc, path[:-1])[path[-1]] = draw(_bad_numbers)
    return doc


def _set(doc: dict, dotted: str, value) -> dict:
    doc = tomllib.loads(tomli_w.dumps(doc))
    *head, last = dotted.split(".")
    node = doc
    for k in head:
        node = node[int(k)] if k.isdigit() else node[k]
    node[int(last) if last.isdigit() else last] = value
    return doc


# Each of these crashed `check` or `run` with a traceback once.
CRASHED_ONCE = {
    "input_delay.toml": ("seed_reproduction.toml", "plant.vcm.input_delay_s", 1e308, "plant.vcm.input_delay_s"),
    "rpm.toml": ("seed_reproduction.toml", "timing.rpm", 1e308, "timing"),
    "mode.toml": ("seed_reproduction.toml", "plant.vcm.modes.0.freq_hz", 1e308, "plant.vcm"),
    "notch.toml": ("seed_reproduction.toml", "design.vcm.notches.0.zeta_pole", 1e308, "design.vcm"),
    "flutter.toml": ("seed_cases.toml", "validation.flutter_scale", 1e308, "validation"),
    "seed.toml": ("seed_cases.toml", "validation.seed", -1, "validation.seed"),
    "n0.toml": ("redesign_vcm_q.toml", "design.pzt_rdob.n0", 2**63 - 1, "design.pzt_rdob.n0"),
    "sectors.toml": ("seed_cases.toml", "timing.sectors", 10**6, "timing.sectors"),
}


@FUZZ
@given(doc=numeric_mutant())
@example(doc=_set(RESOLVED["seed_reproduction.toml"], "plant.vcm.input_delay_s", 1e308))
@example(doc=_set(RESOLVED["seed_reproduction.toml"], "timing.rpm", 1e308))
@example(doc=_set(RESOLVED["seed_cases.toml"], "validation.revolutions", 2**63 - 1))
def test_numeric_mutant_is_a_problem_or_a_problem_error(workdir, doc):
    p = workdir / "numeric.toml"
    p.write_text(tomli_w.dumps(doc), encoding="utf-8")
    check_file(p)


def test_check_refuses_what_crashed_once_in_a_subprocess(tmp_path):
    """The mutants that once gave a traceback, through ``python -m dualservo.cli check``."""
    paths = []
    for name, (source, key, value, _) in CRASHED_ONCE.items():
        p = tmp_path / name
        p.write_text(tomli_w.dumps(_set(RESOLVED[source], key, value)), encoding="utf-8")
        paths.append(str(p))
    run = subprocess.run(
        [sys.executable, "-m", "dualservo.cli", "check", *paths],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert run.returncode == 2, run
    assert "Traceback" not in run.stderr + run.stdout, run.stderr
    assert run.stdout == "", f"a mutant passed check: {run.stdout}"
    keys: dict[str, list[str]] = {}
    for line in run.stderr.splitlines():
        m = _LINE.match(line)
        assert m, f"not an `error: FILE: KEY: reason` line: {line!r}"
        keys.setdefault(Path(m["file"]).name, []).append(m["key"])
    for name, (_, key, value, where) in CRASHED_ONCE.items():
        assert any(k.startswith(where) for k in keys.get(name, [])), f"{key} = {value}: {keys.get(name)}"


@st.composite
def corrupted_bytes(draw) -> bytes:
    text = bytearray(PROBLEM_FILES[draw(st.integers(0, len(PROBLEM_FILES) - 1))].read_bytes())
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, len(text)))
        op = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "duplicate"]))
        if op == "flip" and i < len(text):
            text[i] = draw(st.integers(0, 255))
        elif op == "insert":
            text[i:i] = draw(
                st.binary(min_size=1, max_size=8)
                | st.sampled_from([b"=", b"[", b"]]", b'"', b"\n[x]\n"])
            )
        elif op == "delete":
            del text[i : i + draw(st.integers(1, 64))]
        elif op == "truncate":
            del text[i:]
        else:
            j = draw(st.integers(0, len(text)))
            text[j:j] = text[i : i + draw(st.integers(1, 200))]
    return bytes(text)


@FUZZ
@given(data=corrupted_bytes())
def test_corrupted_file_is_a_problem_or_a_problem_error(workdir, data):
    p = workdir / "corrupted.toml"
    p.write_bytes(data)
    check_file(p)


def test_nan_and_inf_are_bad_input_wherever_a_number_goes(workdir):
    """Each float of seed_reproduction.toml replaced by NaN, then inf: refused at that key."""
    base = SOURCES["seed_reproduction.toml"]
    floats = [path for path in _paths(base) if isinstance(_at(base, path), float)]
    assert len(floats) > 20
    for bad in (math.nan, math.inf):
        for path in floats:
            doc = tomllib.loads(tomli_w.dumps(base))
            _at(doc, path[:-1])[path[-1]] = bad
            p = workdir / "nonfinite.toml"
            p.write_text(tomli_w.dumps(doc), encoding="utf-8")
            with pytest.raises(ProblemError) as exc:
                build(load_problem(p), str(p))
            where = "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in path).lstrip(".")
            assert any(k.startswith(where) for k, _ in exc.value.errors), (
                f"{bad} at {where}: {exc.value.errors}"
            )


# --- the command line -----------------------------------------------------------------------

_LINE = re.compile(r"^error: (?P<file>[^:]+): (?P<key>[^:]+): (?P<reason>.+)$")


def test_check_prints_one_line_per_error_and_exits_2(tmp_path):
    seed = ROOT / "problems" / "seed_reproduction.toml"
    files = {
        "two_errors.toml": (
            f'extends = "{seed}"\n[design.vcm]\ngian = 3.0\n[design.vcm_rdob]\nalpha = 1.5\n',
            ["design.vcm.gian", "design.vcm_rdob.alpha"],
        ),
        "malformed.toml": ("title = [unclosed\n", ["(file)"]),
        "not_utf8.toml": (b'title = "\xff\xfe"\n', ["(file)"]),
        "wrong_types.toml": (
            f'extends = "{seed}"\n[timing]\nrpm = "fast"\nsectors = 2.5\n',
            ["timing.rpm", "timing.sectors"],
        ),
        "design_error.toml": (
            f'extends = "{seed}"\n[design.vcm_rdob]\nn0 = 230\n',
            ["design.vcm_rdob"],
        ),
    }
    paths = []
    for name, (text, _) in files.items():
        p = tmp_path / name
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        paths.append(str(p))
    paths.append(str(seed))
    run = subprocess.run(
        [sys.executable, "-m", "dualservo.cli", "check", *paths],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert run.returncode == 2, run
    assert "Traceback" not in run.stderr, run.stderr
    assert run.stdout.splitlines() == [f"ok: {seed}"]
    lines = run.stderr.splitlines()
    found: dict[str, list[str]] = {}
    for line in lines:
        m = _LINE.match(line)
        assert m, f"not an `error: FILE: KEY: reason` line: {line!r}"
        found.setdefault(Path(m["file"]).name, []).append(m["key"])
    expected = {name: keys for name, (_, keys) in files.items()}
    assert found == expected, f"error keys per file: got {found}, expected {expected}"
