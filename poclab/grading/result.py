"""What a checker returns, and the comparisons the checkers share.

A checker (one per exercise, in the ``checks_*`` modules) takes the student's functions, runs them on small fixed
inputs and compares their output with poclab's own implementation. It returns nothing when the answer is right and
raises :class:`Mistake` with a message a student can act on when it is not. The message names the typical mistake
when the wrong output matches one (a squared distance, a swapped axis, an inverted mask), and otherwise says what
was expected and what came back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class CheckResult:
    """The grade of one exercise: ``passed`` and a one-line ``message`` ("pass" when passed)."""

    name: str
    passed: bool
    message: str

    def line(self) -> str:
        """``PASS name`` or ``FAIL name: message``, the line a check cell prints."""
        return f"PASS {self.name}" if self.passed else f"FAIL {self.name}: {self.message}"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "passed": self.passed, "message": self.message}


class Mistake(Exception):
    """Raised by a checker: the answer is wrong, and the message says how (one line, for a student)."""


def fail(message: str) -> None:
    raise Mistake(message)


def need_callable(answer: Any, name: str) -> None:
    """Mistake unless ``answer`` is a function: students sometimes pass the result of a call instead."""
    if not callable(answer):
        fail(f"pass your function {name} itself (check(..., {name})), not {type(answer).__name__} "
             f"(the result of calling it?)")


def to_numpy(value: Any, what: str) -> np.ndarray:
    """``value`` (numpy array, torch tensor, list or number) as a numpy array; Mistake for None or objects."""
    if value is None:
        fail(f"{what} returned None; did you forget the return statement?")
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor, with or without a graph
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value)
    except Exception:  # noqa: BLE001 -- anything numpy cannot hold is the student's type error
        fail(f"{what} returned a {type(value).__name__}; return a numpy array or a torch tensor")
    if array.dtype == object:
        fail(f"{what} returned a {type(value).__name__} numpy cannot turn into numbers; return an array")
    return array


def need_shape(array: np.ndarray, shape: tuple[int, ...], what: str, hint: str = "") -> None:
    if tuple(array.shape) != tuple(shape):
        fail(f"{what} has shape {tuple(array.shape)}, expected {tuple(shape)}" + (f"; {hint}" if hint else ""))


def to_bool_mask(value: Any, count: int, what: str) -> np.ndarray:
    """A (count,) bool mask from the student's answer; 0/1 integers are accepted, anything else is a Mistake."""
    array = to_numpy(value, what)
    if array.ndim > 1:  # a [T, T, T] array in C order is already in token order
        array = array.reshape(-1)
    need_shape(array, (count,), what, "a mask has one entry per tile, in token order")
    if array.dtype != bool:
        if not np.isin(array, (0, 1)).all():
            fail(f"{what} holds values other than True/False (or 1/0); a mask is a bool array, True = unknown")
        array = array.astype(bool)
    return array


def to_float(value: Any, what: str) -> float:
    """A plain float from a number, a 0-d array or a one-element tensor."""
    array = to_numpy(value, what)
    if array.size != 1:
        fail(f"{what} returned {array.size} numbers of shape {tuple(array.shape)}; return one number")
    return float(array.reshape(()))


def close(a: Any, b: Any, rtol: float = 1e-5, atol: float = 1e-6) -> bool:
    """Same shape and close values (NaN never equals anything, so a NaN answer is never close)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=rtol, atol=atol, equal_nan=False))


def diagnose(got: Any, expected: Any, wrong: list[tuple[Any, str]], what: str, rtol: float = 1e-5,
             atol: float = 1e-6) -> None:
    """Pass when ``got`` is close to ``expected``; else fail with the message of the first typical wrong answer
    (``wrong``: (value, message) pairs) that ``got`` matches, or with what was expected and what came back."""
    if close(got, expected, rtol, atol):
        return
    for value, message in wrong:
        if close(got, value, rtol, atol):
            fail(message)
    got_a, expected_a = np.asarray(got, dtype=np.float64), np.asarray(expected, dtype=np.float64)
    if got_a.shape != expected_a.shape:
        fail(f"{what} has shape {got_a.shape}, expected {expected_a.shape}")
    if got_a.size == 1:
        value, right = float(got_a.reshape(())), float(expected_a.reshape(()))
        hint = "; look for a division by zero" if np.isnan(value) else ""
        fail(f"{what} is {value:.4g} where poclab's answer is {right:.4g}{hint}")
    bad = np.argwhere(~np.isclose(got_a, expected_a, rtol=rtol, atol=atol))
    index = tuple(int(i) for i in bad[0])
    fail(f"{what} differs from poclab's answer at {len(bad)} of {got_a.size} entries, first at index "
         f"{index if len(index) > 1 else index[0]}: yours {got_a[index]:.4g}, expected {expected_a[index]:.4g}")
