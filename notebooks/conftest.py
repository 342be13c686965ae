"""nbval, with the notebooks' printed numbers compared as numbers.

Strict nbval compares every text output character for character with the one stored in the notebook. The notebooks
print metric tables, face counts and training losses whose last digits depend on the last bits of floating-point
sums, and those bits can differ between processors even on one thread with fixed kernel flags (the Makefile's
NOTEBOOK_ENV): torch, MKL and oneDNN choose code paths and block sizes per processor model. So this file makes nbval
compare the numbers in a text output with a tolerance, and everything else in it exactly:

- by default a decimal may differ from the stored one by a unit of its last printed digit or by 0.01 %, an integer
  by 0.1 % (so a count under 1,000 must match): enough for rounding noise in a metric table or the few triangles
  that marching cubes adds or drops where an SDF value near zero changes sign, too little for a changed model or
  metric to pass;
- in a cell tagged ``numbers-from-training`` (cell metadata, invisible when the notebook is read) the numbers come
  from a model trained in the notebook, where each optimizer step carries a difference forward: 5 %, or three units
  of the last printed digit.

A cell's outputs still have to have the same kinds, in the same order, with the same words and layout.

nbval stops each kernel at once, so a notebook's own clean-up of its temporary files (``TemporaryDirectory``) never
runs: the kernels get a temporary folder of this test session's (``TMPDIR``), removed when the session ends.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass

import nbformat
from nbval.plugin import IPyNbCell

TRAINING_TAG = "numbers-from-training"

# A number that stands on its own: not a digit inside a word, a hash or an identifier such as "r64" or "ex01".
NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.(\d+))?(?:[eE]([-+]?\d+))?(?![\w])")


@dataclass(frozen=True)
class Tolerance:
    relative: float  # of a stored decimal's magnitude
    integer_relative: float  # of a stored integer's magnitude
    last_digit_units: float  # units of a stored decimal's last printed digit
    integers_by_units: bool  # whether integers are allowed last_digit_units too


DEFAULT = Tolerance(relative=1e-4, integer_relative=1e-3, last_digit_units=1, integers_by_units=False)
TRAINING = Tolerance(relative=5e-2, integer_relative=5e-2, last_digit_units=3, integers_by_units=True)


def _last_digit_unit(match: re.Match) -> float | None:
    """The value of one unit in the last printed digit of a number, or None for an integer."""
    decimals, exponent = match.group(1), match.group(2)
    if decimals is None and exponent is None:
        return None
    return 10.0 ** (int(exponent or 0) - len(decimals or ""))


def numbers_close(test: str, stored: str, tolerance: Tolerance = DEFAULT) -> bool:
    """Whether ``test`` is ``stored`` with each number within ``tolerance`` of the stored one and the rest equal."""
    if test == stored:
        return True
    test_numbers, stored_numbers = list(NUMBER.finditer(test)), list(NUMBER.finditer(stored))
    if len(test_numbers) != len(stored_numbers) or NUMBER.sub("#", test) != NUMBER.sub("#", stored):
        return False
    for new, old in zip(test_numbers, stored_numbers):
        a, b = float(new.group(0)), float(old.group(0))
        unit = _last_digit_unit(old)
        if unit is not None:
            allowed = max(tolerance.relative * abs(b), tolerance.last_digit_units * unit)
        else:
            allowed = tolerance.integer_relative * abs(b)
            if tolerance.integers_by_units:
                allowed = max(allowed, tolerance.last_digit_units)
        if not math.isclose(a, b, rel_tol=0.0, abs_tol=allowed * (1 + 1e-9)):
            return False
    return True


def _texts(output) -> dict[str, str]:
    """The text an output shows, by where it sits: a stream's text, or a result's plain-text form."""
    if output.get("output_type") == "stream":
        return {"text": output.get("text", "")}
    text = output.get("data", {}).get("text/plain")
    return {"text/plain": text} if isinstance(text, str) else {}


def _with_stored_text(test, stored, key: str):
    """``test`` with the text at ``key`` (a stream's "text", or a result's "text/plain") taken from ``stored``."""
    test = nbformat.from_dict(dict(test))
    if key == "text":
        test["text"] = stored["text"]
    else:
        test["data"] = dict(test["data"], **{key: stored["data"][key]})
    return test


def _with_stored_numbers(test_outputs, stored_outputs, tolerance: Tolerance) -> list:
    """``test_outputs``, where a text is within tolerance of the stored one, with the stored text in its place."""
    snapped = list(test_outputs)
    for position, (test, stored) in enumerate(zip(test_outputs, stored_outputs)):
        if (test.get("output_type"), test.get("name")) != (stored.get("output_type"), stored.get("name")):
            continue
        stored_texts = _texts(stored)
        for key, text in _texts(test).items():
            if key in stored_texts and numbers_close(text, stored_texts[key], tolerance):
                snapped[position] = _with_stored_text(snapped[position], stored, key)
    return snapped


# nbval has no hook for a comparison of one's own, so its method is wrapped: an output within tolerance of the stored
# one takes the stored text, and nbval's exact comparison (and its report of a difference) does the rest.
_compare_exactly = IPyNbCell.compare_outputs


def _compare_numbers_within_tolerance(self, test, ref, skip_compare=None):
    tolerance = TRAINING if TRAINING_TAG in self.cell.get("metadata", {}).get("tags", []) else DEFAULT
    return _compare_exactly(self, _with_stored_numbers(test, ref, tolerance), ref, skip_compare)


IPyNbCell.compare_outputs = _compare_numbers_within_tolerance


def pytest_configure(config) -> None:
    config.notebook_tmp = tempfile.mkdtemp(prefix="poclab-nbval-")
    os.environ["TMPDIR"] = config.notebook_tmp  # read by every kernel nbval starts from now on


def pytest_unconfigure(config) -> None:
    shutil.rmtree(getattr(config, "notebook_tmp", ""), ignore_errors=True)
