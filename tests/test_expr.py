"""Case-file expressions: the documented forms give hand-computed numbers; everything else is
refused before anything runs (no user text reaches Python's eval)."""
import math

import numpy as np
import pytest

from pfem2mpi.config import CaseError, check_expression
from pfem2mpi.expr import ExpressionError, evaluate, parse, variables

X = np.array([0.0, 0.5, 2.0])
Y = np.array([0.0, 0.205, 0.41])


@pytest.mark.parametrize("text, expected", [
    ("4*1.5*y*(0.41-y)/0.41**2", [0.0, 1.5, 0.0]),            # DFG inflow
    ("1.5*sin(pi*t/8)", [1.5 * math.sin(math.pi / 2)] * 3),     # at t = 4
    ("-x**2 + 3*x - 1", [-1.0, 0.25, 1.0]),
    ("+x - -y", [0.0, 0.705, 2.41]),
    ("7 % 3 + x % 1.5", [1.0, 1.5, 1.5]),
    ("where(x < 1, 1, 0)", [1.0, 1.0, 0.0]),
    ("where(0 < x <= 0.5, x, -1)", [-1.0, 0.5, -1.0]),          # a chained comparison
    ("(x >= 0.5) * 2", [0.0, 2.0, 2.0]),
    ("minimum(x, 1) + maximum(y, 0.3)", [0.3, 0.8, 1.41]),
    ("sqrt(abs(-x)) * exp(0) + log(e)", [1.0, 1 + math.sqrt(0.5), 1 + math.sqrt(2.0)]),
    ("tanh(0) + arctan2(1, 1) + cos(0) + sign(-x) + floor(x) + ceil(y)",
     [math.pi / 4 + 1 + 0 + 0 + 0, math.pi / 4 + 1 - 1 + 0 + 1, math.pi / 4 + 1 - 1 + 2 + 1]),
    ("log10(100) * sinh(0) + cosh(0) + tan(0) + arcsin(0) + arccos(1) + arctan(0)", [1.0] * 3),
    ("z + 2", [2.0] * 3),                       # z is 0 on a 2D mesh
    ("1e-3", [1e-3] * 3),
])
def test_documented_expressions_give_hand_computed_values(text, expected):
    assert np.allclose(evaluate(text, X, Y, 4.0), expected, rtol=1e-14, atol=1e-14)


@pytest.mark.timeout(60)      # a hang guard: 9**9**9 as a Python integer would not finish
def test_numbers_and_overflow_are_floats_not_errors():
    assert np.allclose(evaluate(2, X, Y, 0.0), 2.0)
    v = evaluate("x/0", X, Y, 0.0)                   # 0/0 and 1/0: nan and inf, no exception
    assert np.isnan(v[0]) and np.isinf(v[1:]).all()
    assert np.isinf(evaluate("9**9**9", X, Y, 0.0)).all()    # a float power: no huge integer
    assert np.isnan(evaluate("(-8)**(1/3)", X, Y, 0.0)).all()   # no complex numbers


def test_variables_used():
    assert variables("sin(t) * y") == {"t", "y"}
    assert variables("pi * 2") == set()


ESCAPES = {
    "comprehension": "[ q.__class__.__base__.__subclasses__() for q in [()]][0]*0 + 1",
    "attribute": "x.__class__",
    "attribute of a number": "(1).real",
    "dunder name": "__builtins__",
    "import": "__import__('os').system('true')",
    "call of a name not listed": "open('/etc/passwd')",
    "eval": "eval('1')",
    "lambda": "(lambda: 1)()",
    "subscript": "x[0]",
    "string": "'1'",
    "keyword argument": "where(x < 1, 1, y=0)",
    "star argument": "maximum(*[x, y])",
    "walrus": "(q := 1)",
    "boolean operator": "x and y",
    "conditional": "1 if x else 0",
    "numpy name": "np.sin(x)",
    "set": "{1}",
    "call of a call": "sin(x)(1)",
    "f-string": "f'{x}'",
    "True": "True",
    "complex": "1j",
    "too many arguments": "sin(x, y)",
}


@pytest.mark.parametrize("what", sorted(ESCAPES))
def test_escape_attempts_are_refused_with_the_key_and_token(what):
    text = ESCAPES[what]
    with pytest.raises(ExpressionError):
        parse(text)
    with pytest.raises(CaseError) as e:
        check_expression(text, "case.toml: boundary.inlet.velocity[0]")
    msg = str(e.value)
    assert msg.startswith(f"case.toml: boundary.inlet.velocity[0] = {text!r}: ")
    assert "\n" not in msg


def test_refused_tokens_are_named():
    for text, token in [("x.__class__", "'x.__class__'"), ("open('f')", "call of 'open'"),
                        ("2*q", "unknown name 'q'"), ("x[0]", "'x[0]' (Subscript)"),
                        ("sin(x, y)", "sin takes 1 argument(s), got 2")]:
        with pytest.raises(ExpressionError, match=token.replace("(", r"\(").replace(")", r"\)")
                           .replace("[", r"\[").replace("]", r"\]")):
            parse(text)


def test_long_and_deep_expressions_are_refused_not_crashing():
    with pytest.raises(ExpressionError, match="longer than"):
        parse("x+" * 2000 + "1")
    with pytest.raises(ExpressionError):
        parse("-" * 1500 + "x")
    with pytest.raises(CaseError, match="finite number"):
        check_expression(float("inf"), "case.toml: initial.velocity[0]")


def test_deep_nesting_and_huge_literals_are_refused_at_the_check():
    """Both passed the check and then crashed the evaluation (RecursionError, OverflowError)."""
    for text, why in [(("sin(" + "----") * 180 + "x" + ")" * 180, "nested more than 200 deep"),
                      ("1" + "0" * 400, "too large for a float")]:
        with pytest.raises(CaseError, match=why):
            check_expression(text, "case.toml: initial.velocity[0]")
    deep = "sin(" * 199 + "x" + ")" * 199         # within the limit: evaluates
    assert np.allclose(evaluate(deep, X, Y, 0.0)[0], 0.0)
    flat = "+".join(["x"] * 150)                   # a flat sum nests one level a term
    assert np.allclose(evaluate(flat, X, Y, 0.0), 150 * np.asarray(X))
