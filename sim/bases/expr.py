"""A small, safe evaluator for user-written array expressions (scene files).

Scene files give per-root functions as text, for example the root number
density ``"1 + 0.5*cos(phi)"`` or ``"where(theta > 3.5, 2.0, 1.0)"``. The text
is parsed with :mod:`ast` and turned into a tree of NumPy calls; nothing is
ever passed to :func:`eval`. Only these are accepted:

- numeric literals (int or float; not bool, complex, strings),
- the variable names the caller allows, and the constant ``pi``,
- ``+ - * / **``, unary ``-`` and ``+``,
- comparisons ``< <= > >= == !=`` (chains such as ``0 < phi < 1`` mean
  ``(0 < phi) & (phi < 1)``); comparisons give 0.0 / 1.0 so that
  ``"1 + 2*(theta > 3.5)"`` works,
- calls of ``sin cos tan exp log sqrt abs minimum maximum clip where``
  (their NumPy versions), positional arguments only.

Anything else raises :class:`ExpressionError` naming the offending token.
"""

from __future__ import annotations

import ast
import operator
from collections.abc import Callable

import numpy as np

__all__ = ["ExpressionError", "compile_expression"]

_MAX_LENGTH = 2000

# name -> (numpy function, allowed positional argument counts)
_FUNCTIONS: dict[str, tuple[Callable[..., np.ndarray], tuple[int, ...]]] = {
    "sin": (np.sin, (1,)),
    "cos": (np.cos, (1,)),
    "tan": (np.tan, (1,)),
    "exp": (np.exp, (1,)),
    "log": (np.log, (1,)),
    "sqrt": (np.sqrt, (1,)),
    "abs": (np.abs, (1,)),
    "minimum": (np.minimum, (2,)),
    "maximum": (np.maximum, (2,)),
    "clip": (np.clip, (3,)),
    "where": (np.where, (3,)),
}
_CONSTANTS = {"pi": np.float64(np.pi)}
_BINARY = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_BINARY_SYMBOL = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_COMPARE = {
    ast.Lt: np.less,
    ast.LtE: np.less_equal,
    ast.Gt: np.greater,
    ast.GtE: np.greater_equal,
    ast.Eq: np.equal,
    ast.NotEq: np.not_equal,
}

_Node = Callable[[dict[str, np.ndarray]], np.ndarray | float]


class ExpressionError(ValueError):
    """A user expression is malformed or uses something that is not allowed."""


def _token(text: str, node: ast.AST) -> str:
    segment = ast.get_source_segment(text, node)
    if segment is None:
        segment = type(node).__name__
    col = getattr(node, "col_offset", None)
    where = f" at column {col + 1}" if col is not None else ""
    return f"{segment!r}{where}"


def _reject(text: str, node: ast.AST, what: str) -> ExpressionError:
    return ExpressionError(f"expression {text!r}: {what} {_token(text, node)} is not allowed")


class _Compiler:
    """Turns a validated AST into nested closures over NumPy operations."""

    def __init__(self, text: str, names: tuple[str, ...]) -> None:
        self.text = text
        self.names = names

    def build(self, node: ast.AST) -> _Node:
        text = self.text
        if isinstance(node, ast.Constant):
            value = node.value
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise _reject(text, node, "literal")
            # Literals become float64 so that "10**10**10" overflows to inf
            # instead of running an unbounded Python integer power.
            number = np.float64(value)
            return lambda env: number
        if isinstance(node, ast.Name):
            name = node.id
            if name in self.names:
                return lambda env: env[name]
            if name in _CONSTANTS:
                constant = _CONSTANTS[name]
                return lambda env: constant
            if name in _FUNCTIONS:
                raise ExpressionError(
                    f"expression {text!r}: function {name!r} must be called, e.g. {name}(x)"
                )
            allowed = ", ".join((*self.names, *_CONSTANTS))
            raise ExpressionError(
                f"expression {text!r}: name {_token(text, node)} is not allowed "
                f"(allowed names: {allowed})"
            )
        if isinstance(node, ast.BinOp):
            op = _BINARY.get(type(node.op))
            if op is None:
                raise _reject(text, node, "operator in")
            left, right = self.build(node.left), self.build(node.right)
            return lambda env: op(left(env), right(env))
        if isinstance(node, ast.UnaryOp):
            operand = self.build(node.operand)
            if isinstance(node.op, ast.USub):
                return lambda env: -operand(env)
            if isinstance(node.op, ast.UAdd):
                return operand
            raise _reject(text, node, "unary operator in")
        if isinstance(node, ast.Compare):
            ops = []
            for op_node in node.ops:
                fn = _COMPARE.get(type(op_node))
                if fn is None:
                    raise _reject(text, node, "comparison")
                ops.append(fn)
            terms = [self.build(node.left), *(self.build(c) for c in node.comparators)]

            def compare(env: dict[str, np.ndarray]) -> np.ndarray:
                values = [t(env) for t in terms]
                result = ops[0](values[0], values[1])
                for k in range(1, len(ops)):
                    result = np.logical_and(result, ops[k](values[k], values[k + 1]))
                return np.asarray(result, dtype=np.float64)

            return compare
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name):
                raise _reject(text, node.func, "call of")
            fname = node.func.id
            if fname not in _FUNCTIONS:
                allowed = " ".join(_FUNCTIONS)
                raise ExpressionError(
                    f"expression {text!r}: function {_token(text, node.func)} is not allowed "
                    f"(allowed functions: {allowed})"
                )
            if node.keywords:
                raise _reject(text, node.keywords[0], "keyword argument")
            for arg in node.args:
                if isinstance(arg, ast.Starred):
                    raise _reject(text, arg, "starred argument")
            fn, arities = _FUNCTIONS[fname]
            if len(node.args) not in arities:
                raise ExpressionError(
                    f"expression {text!r}: {fname}() takes {arities[0]} argument(s), "
                    f"got {len(node.args)} at column {node.col_offset + 1}"
                )
            args = [self.build(a) for a in node.args]
            return lambda env: fn(*(a(env) for a in args))
        if isinstance(node, ast.Attribute):
            raise _reject(text, node, "attribute access")
        if isinstance(node, ast.Subscript):
            raise _reject(text, node, "subscript")
        if isinstance(node, ast.BoolOp):
            raise ExpressionError(
                f"expression {text!r}: 'and'/'or' in {_token(text, node)} is not allowed; "
                "use where(), minimum() or maximum()"
            )
        raise _reject(text, node, type(node).__name__)


def compile_expression(text: str, names: tuple[str, ...]) -> Callable[..., np.ndarray]:
    """Compile a restricted arithmetic expression of ``names`` into a NumPy function.

    Args:
        text: the expression, e.g. ``"1 + 0.5*cos(phi)"``.
        names: the variable names it may use, e.g. ``("phi", "theta")``.

    Returns:
        ``f(*arrays)`` or ``f(**arrays)`` (one array-like per name, in the order of
        ``names``): a float64 array with the broadcast shape of the inputs. Floating
        point warnings are suppressed; callers check the result for NaN or inf.

    Raises:
        ExpressionError: on a syntax error or any construct outside the allowed set;
            the message quotes the offending token and its column.
    """
    if not isinstance(text, str):
        raise ExpressionError(f"expression must be a string, got {type(text).__name__}")
    for name in names:
        if not name.isidentifier():
            raise ValueError(f"variable name {name!r} is not an identifier")
    if len(text) > _MAX_LENGTH:
        raise ExpressionError(f"expression is longer than {_MAX_LENGTH} characters")
    if not text.strip():
        raise ExpressionError("expression is empty")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        col = f" at column {exc.offset}" if exc.offset else ""
        raise ExpressionError(f"expression {text!r}: syntax error{col}: {exc.msg}") from None
    # Positions refer to the stripped text.
    compiler = _Compiler(text.strip(), tuple(names))
    try:
        root = compiler.build(tree.body)
    except RecursionError:
        raise ExpressionError(f"expression {text!r} is nested too deeply") from None
    names = tuple(names)

    def evaluate(*args: object, **kwargs: object) -> np.ndarray:
        if args and kwargs:
            raise TypeError("pass the variables either all by position or all by keyword")
        if args:
            if len(args) != len(names):
                raise TypeError(f"expected {len(names)} arrays {names}, got {len(args)}")
            values = dict(zip(names, args, strict=True))
        else:
            missing = [n for n in names if n not in kwargs]
            extra = [n for n in kwargs if n not in names]
            if missing or extra:
                raise TypeError(f"expected keywords {names}, missing {missing}, unknown {extra}")
            values = dict(kwargs)
        env = {n: np.asarray(v, dtype=np.float64) for n, v in values.items()}
        shape = np.broadcast_shapes(*(a.shape for a in env.values())) if env else ()
        with np.errstate(all="ignore"):
            try:
                result = np.asarray(root(env), dtype=np.float64)
            except RecursionError:
                raise ExpressionError(f"expression {text!r} is nested too deeply") from None
        return np.array(np.broadcast_to(result, shape), dtype=np.float64)

    evaluate.__doc__ = f"Evaluate {text!r} over arrays {names}."
    return evaluate
