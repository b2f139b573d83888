"""Expressions in case files (boundary values, initial fields): parsed with `ast`, checked
against a whitelist and evaluated by walking the checked tree on numpy arrays.  No user text
is ever handed to Python's `eval`/`exec`.

What an expression may contain (README, "Expressions"):
- numbers (read as floats, so `10**400` is inf, never a huge integer);
- the names x, y, z (coordinates), t (time), pi, e;
- + - * / ** % , unary + and -, parentheses;
- comparisons < <= > >= == != (chains allowed; they give 1.0 / 0.0, for use in `where`);
- calls of the functions in FUNCTIONS, with positional arguments only.
Anything else (attributes, subscripts, strings, lambdas, comprehensions, keywords, other names,
other calls) is rejected with ExpressionError naming the offending token.
"""
import ast
import functools
import math
import operator

import numpy as np

VARIABLES = ("x", "y", "z", "t")
CONSTANTS = {"pi": math.pi, "e": math.e}
# name -> (numpy function, number of arguments)
FUNCTIONS = {
    "sin": (np.sin, 1), "cos": (np.cos, 1), "tan": (np.tan, 1),
    "arcsin": (np.arcsin, 1), "arccos": (np.arccos, 1), "arctan": (np.arctan, 1),
    "arctan2": (np.arctan2, 2), "sinh": (np.sinh, 1), "cosh": (np.cosh, 1),
    "tanh": (np.tanh, 1), "exp": (np.exp, 1), "log": (np.log, 1), "log10": (np.log10, 1),
    "sqrt": (np.sqrt, 1), "abs": (np.abs, 1), "sign": (np.sign, 1), "floor": (np.floor, 1),
    "ceil": (np.ceil, 1), "minimum": (np.minimum, 2), "maximum": (np.maximum, 2),
    "where": (np.where, 3),
}
BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
          ast.Div: operator.truediv, ast.Pow: operator.pow, ast.Mod: operator.mod}
UNARY = {ast.USub: operator.neg, ast.UAdd: operator.pos}
COMPARE = {ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt, ast.GtE: operator.ge,
           ast.Eq: operator.eq, ast.NotEq: operator.ne}
MAX_LENGTH = 2000       # characters: a boundary formula, not a program
MAX_DEPTH = 200         # nesting of operations and calls (each term of a flat sum is a level)


class ExpressionError(ValueError):
    """The expression is not one of the documented forms; the message names the token."""


def allowed():
    """One line listing what an expression may use (for error messages)."""
    return (f"numbers, {', '.join(VARIABLES)}, {', '.join(CONSTANTS)}, + - * / ** %, "
            f"comparisons, and the functions {', '.join(FUNCTIONS)}")


def _token(node):
    """The source text of a node, for messages."""
    try:
        return ast.unparse(node)
    except Exception:     # noqa: BLE001 - only for the message
        return type(node).__name__


def _check(node, depth=0):
    """Raise ExpressionError at the first node outside the whitelist, or nested deeper than
    MAX_DEPTH (evaluation recurses as deep, and holds an array per level)."""
    if depth > MAX_DEPTH:
        raise ExpressionError(f"nested more than {MAX_DEPTH} deep")
    depth += 1
    if isinstance(node, ast.Expression):
        return _check(node.body, depth)
    if isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ExpressionError(f"{_token(node)!r} is not a number")
        try:
            float(v)
        except OverflowError:
            raise ExpressionError(f"the number {str(v)[:20]}... is too large for a float") from None
        return
    if isinstance(node, ast.Name):
        if node.id not in VARIABLES and node.id not in CONSTANTS:
            raise ExpressionError(f"unknown name {node.id!r}")
        return
    if isinstance(node, ast.BinOp):
        if type(node.op) not in BINARY:
            raise ExpressionError(f"operator in {_token(node)!r} is not allowed")
        _check(node.left, depth)
        return _check(node.right, depth)
    if isinstance(node, ast.UnaryOp):
        if type(node.op) not in UNARY:
            raise ExpressionError(f"operator in {_token(node)!r} is not allowed")
        return _check(node.operand, depth)
    if isinstance(node, ast.Compare):
        if any(type(op) not in COMPARE for op in node.ops):
            raise ExpressionError(f"comparison in {_token(node)!r} is not allowed")
        for n in [node.left] + node.comparators:
            _check(n, depth)
        return
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            raise ExpressionError(f"call of {_token(node.func)!r} is not allowed")
        if node.keywords or any(isinstance(a, ast.Starred) for a in node.args):
            raise ExpressionError(f"{_token(node)!r}: functions take positional arguments only")
        n = FUNCTIONS[node.func.id][1]
        if len(node.args) != n:
            raise ExpressionError(f"{node.func.id} takes {n} argument(s), got {len(node.args)}")
        for a in node.args:
            _check(a, depth)
        return
    raise ExpressionError(f"{_token(node)!r} ({type(node).__name__}) is not allowed")


@functools.lru_cache(maxsize=256)
def parse(text):
    """The checked tree of an expression; raises ExpressionError."""
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"longer than {MAX_LENGTH} characters")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as e:
        raise ExpressionError(f"does not parse ({e.msg})") from None
    except (ValueError, RecursionError, MemoryError):
        raise ExpressionError("does not parse") from None
    try:
        _check(tree)
    except RecursionError:
        raise ExpressionError(f"nested more than {MAX_DEPTH} deep") from None
    return tree.body


def _value(node, env):
    if isinstance(node, ast.Constant):      # numpy scalars: 1/0 is inf, 10**400 inf, no raise
        return np.float64(node.value)
    if isinstance(node, ast.Name):
        return env[node.id] if node.id in env else np.float64(CONSTANTS[node.id])
    if isinstance(node, ast.BinOp):
        return BINARY[type(node.op)](_value(node.left, env), _value(node.right, env))
    if isinstance(node, ast.UnaryOp):
        return UNARY[type(node.op)](_value(node.operand, env))
    if isinstance(node, ast.Compare):
        left, result = _value(node.left, env), True
        for op, right in zip(node.ops, node.comparators):
            right = _value(right, env)
            result = np.logical_and(result, COMPARE[type(op)](left, right))
            left = right
        return np.asarray(result, dtype=float)
    if isinstance(node, ast.Call):
        return FUNCTIONS[node.func.id][0](*(_value(a, env) for a in node.args))
    raise ExpressionError(f"{_token(node)!r} is not allowed")      # unreachable after _check


def variables(text):
    """The names of VARIABLES that the expression uses."""
    return {n.id for n in ast.walk(parse(text)) if isinstance(n, ast.Name) and n.id in VARIABLES}


def evaluate(text, x, y, t, z=None):
    """Evaluate a number or a checked expression on coordinate arrays at time t, as a float array
    of x's shape.  Division by zero and the like give inf/nan (no warning): callers check
    finiteness where it matters."""
    shape = np.shape(x)
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return np.full(shape, float(text))
    tree = parse(text)
    env = {"x": np.asarray(x, dtype=float), "y": np.asarray(y, dtype=float),
           "z": np.zeros(shape) if z is None else np.asarray(z, dtype=float), "t": np.float64(t)}
    with np.errstate(all="ignore"):
        val = _value(tree, env)
    return np.broadcast_to(np.asarray(val, dtype=float), shape).copy()


def evaluate_at(text, points, t):
    """evaluate() at the points (n, d) of a 2D or 3D mesh (z = 0 in 2D)."""
    return evaluate(text, points[:, 0], points[:, 1], t, points[:, 2] if points.shape[1] > 2 else None)
