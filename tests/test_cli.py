"""Fuzz tests (hypothesis) of the ``key=value`` parser: any text parses to a dict or raises
ConfigError, well-formed values round-trip, and logspace/linspace keep their ends."""

import math
import re

import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from jaxcsdac.cli import MAX_POINTS, parse_overrides
from jaxcsdac.config import ConfigError

# derandomize: the same 300 examples on every run, so that CI is not a lottery; a new seed
# is a deliberate change (hypothesis found linspace's subnormal rounding this way).
FUZZ = settings(max_examples=300, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])

# the characters Hydra's grammar gives a meaning to, and a few it does not
GRAMMAR = "abcxyz019_=.,:[]{}()'\"\\ $@+~-eE/*?#%\t\n\x00é"


def parse_or_config_error(argv):
    try:
        out = parse_overrides(argv)
    except ConfigError as e:
        assert "\n" not in str(e)
        return None
    assert isinstance(out, dict)
    return out


@FUZZ
@given(st.lists(st.one_of(st.text(), st.text(alphabet=GRAMMAR, max_size=40),
                          st.text(alphabet=GRAMMAR, max_size=20).map(lambda s: "a=" + s)),
                max_size=4))
@example(["a=" + "[" * 3000])
@example(["a=" + "[" * 200 + "]" * 200])
@example(["=1"])
@example(["+a=1", "~b=2", "c@pkg=3", "++d=4"])
@example(["a=choice(1,2)"])
@example(["a=${b}", "b=1"])
@example(["a=1", "a=2"])
def test_any_text_parses_or_is_a_config_error(argv):
    assume(not any(a in ("-h", "--help") for a in argv))
    out = parse_or_config_error(argv)
    if out is not None:
        assert set(out) <= {a.split("=", 1)[0].strip() for a in argv}


KEYWORDS = {"true", "false", "null", "nan", "inf", "infinity"}
keys = st.from_regex(r"[a-z][a-z0-9_]{0,12}", fullmatch=True).filter(
    lambda k: k not in KEYWORDS)
bare_strings = st.from_regex(r"[a-z][a-z0-9_]{0,10}", fullmatch=True).filter(
    lambda s: s.lower() not in KEYWORDS and not re.fullmatch(r"[ei0-9_]*", s))
quoted_strings = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126,
                                                exclude_characters="'\\$"), max_size=20)
scalars = st.one_of(
    st.integers(-(10**12), 10**12), st.floats(allow_nan=False, allow_infinity=False),
    st.booleans(), bare_strings, quoted_strings.map(lambda s: ("quoted", s)))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4), max_leaves=10)


def to_text(v):
    if isinstance(v, tuple):  # ("quoted", s)
        return "'" + v[1] + "'"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ",".join(to_text(x) for x in v) + "]"
    return str(v)


def to_python(v):
    if isinstance(v, tuple):
        return v[1]
    if isinstance(v, list):
        return [to_python(x) for x in v]
    return v


def same(a, b):
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(same, a, b))
    return type(a) is type(b) and a == b


@FUZZ
@given(st.dictionaries(keys, values, min_size=1, max_size=5))
@example({"hidden": [128, 128], "mu1": 0.5, "progress": False, "run_dir": ("quoted", "r 1")})
@example({"a": 1e-300, "b": -0.0, "c": 1e16, "d": 5e-324, "e": ("quoted", "")})
def test_well_formed_values_round_trip(flat):
    argv = [f"{k}={to_text(v)}" for k, v in flat.items()]
    out = parse_overrides(argv)
    want = {k: to_python(v) for k, v in flat.items()}
    assert out.keys() == want.keys()
    for k in want:
        assert same(out[k], want[k]), (k, out[k], want[k])


ends = st.floats(allow_nan=False, allow_infinity=False, width=64)
counts = st.integers(1, 60)


@FUZZ
@given(ends, ends, counts)
@example(1e308, -1e308, 3)
@example(-1.7e308, 1.7e308, 5)
@example(0.0, 1.0, 11)
@example(5e-324, 5e-324, 3)  # found by a CI run: the middle value rounded to 0
def test_linspace_keeps_ends_and_count(a, b, n):
    try:
        out = parse_overrides([f"x=linspace({a!r},{b!r},{n})"])["x"]
    except ConfigError as e:
        assert "linspace" in str(e) and "overflows" in str(e)
        return
    assert len(out) == n and all(isinstance(v, float) and math.isfinite(v) for v in out)
    assert out[0] == a
    if n > 1:
        assert out[-1] == b
    lo, hi = min(a, b), max(a, b)
    tol = 1e-12 * max(abs(a), abs(b))
    assert all(lo - tol <= v <= hi + tol for v in out)


@FUZZ
@given(st.floats(1e-300, 1e300), st.floats(1e-300, 1e300), counts)
@example(0.01, 100.0, 25)
@example(3.0, 3.0, 4)
def test_logspace_keeps_ends_and_count(a, b, n):
    out = parse_overrides([f"x=logspace({a!r},{b!r},{n})"])["x"]
    assert len(out) == n and all(isinstance(v, float) and v > 0 for v in out)
    assert out[0] == a
    if n > 1:
        assert out[-1] == b
    logs = [math.log10(v) for v in out]
    steps = [y - x for x, y in zip(logs, logs[1:], strict=False)]
    if steps:  # even in log10
        assert max(steps) - min(steps) <= 1e-9 * max(1.0, abs(math.log10(a)),
                                                      abs(math.log10(b)))


def test_logspace_example_values():
    assert parse_overrides(["x=logspace(1,1000,4)"])["x"] == pytest.approx([1, 10, 100, 1000])
    assert parse_overrides(["x=linspace(0,1,5)"])["x"] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert parse_overrides(["x=linspace(2,5,1)", "y=logspace(7,9,1)"]) == {"x": [2.0],
                                                                          "y": [7.0]}


@pytest.mark.parametrize("arg, needle", [
    ("x=linspace(0,1,0)", "num"), ("x=linspace(0,1,-3)", "num"),
    ("x=logspace(1,10,0)", "num"), (f"x=linspace(0,1,{MAX_POINTS + 1})", "num"),
    ("x=linspace(0,1,2.5)", "num"), ("x=linspace(0,1,true)", "num"),
    ("x=linspace(0,1,abc)", "num"), ("x=linspace(0,1)", "linspace"),
    ("x=linspace(0,1,2,3)", "linspace"), ("x=linspace(a,1,3)", "start"),
    ("x=logspace(0,100,3)", "positive"), ("x=logspace(-1,100,3)", "positive"),
    ("x=logspace(1,-100,3)", "positive"), ("x=linspace(inf,1,3)", "finite"),
    ("x=logspace(1,nan,3)", "finite"), ("x=linspace(0,1,3", "x"),
    ("x=linspace([1],2,3)", "start"),
])
def test_space_bad_arguments_are_config_errors(arg, needle):
    with pytest.raises(ConfigError, match=re.escape(needle)) as e:
        parse_overrides([arg])
    assert "\n" not in str(e.value)
