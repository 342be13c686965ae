"""The comparison of notebook outputs that nbval runs with (notebooks/conftest.py): numbers within a tolerance of
the stored ones, everything else exact."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def outputs():
    spec = importlib.util.spec_from_file_location("notebook_outputs", ROOT / "notebooks" / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


def test_rounding_noise_in_the_last_digit_passes_and_a_changed_result_does_not(outputs):
    stored = "half  SLT  0.8894  40.655  11.3959"
    assert outputs.numbers_close("half  SLT  0.8895  40.656  11.3960", stored)
    assert not outputs.numbers_close("half  SLT  0.8896  40.655  11.3959", stored)  # two units
    assert not outputs.numbers_close("half  SLT  0.8894  40.670  11.3959", stored)
    assert not outputs.numbers_close("half  SLT  0.8894  40.655  11.3959  1.0", stored)  # one number more


def test_integers_pass_within_a_permille_and_small_counts_must_match(outputs):
    assert outputs.numbers_close("completion: 34196 faces", "completion: 34190 faces")
    assert not outputs.numbers_close("completion: 34150 faces", "completion: 34192 faces")
    assert not outputs.numbers_close("42 near +1", "43 near +1")
    assert not outputs.numbers_close("8 of 64 tiles given", "8 of 63 tiles given")


def test_a_training_cell_allows_more_but_not_anything(outputs):
    training = outputs.TRAINING
    assert outputs.numbers_close("l1_masked  1.222 at step 9 -> 0.519", "l1_masked  1.228 at step 9 -> 0.520",
                                 training)
    assert outputs.numbers_close("42 near +1", "43 near +1", training)
    assert not outputs.numbers_close("l1_masked  1.400 at step 9", "l1_masked  1.228 at step 9", training)
    assert not outputs.numbers_close("9 in between", "0 in between", training)


def test_the_words_and_the_digits_inside_names_are_compared_exactly(outputs):
    assert not outputs.numbers_close("20 near -1", "20 near +1")  # a sign is part of the number
    assert not outputs.numbers_close("shapes-r65-s0: 0.500", "shapes-r64-s0: 0.500")
    assert not outputs.numbers_close("ex02 0.500", "ex01 0.500")
    assert not outputs.numbers_close("0.500 faces", "0.500 tiles")


def test_scientific_notation_counts_units_of_the_mantissas_last_digit(outputs):
    assert outputs.numbers_close("lr 1.1e-05", "lr 1.0e-05")
    assert not outputs.numbers_close("lr 1.3e-05", "lr 1.0e-05")


def test_an_output_within_tolerance_takes_the_stored_text_and_one_outside_keeps_its_own(outputs):
    stored = [nbformat.v4.new_output("stream", name="stdout", text="CD 40.655\n"),
              nbformat.v4.new_output("execute_result", data={"text/plain": "Row(34192 faces)"})]
    close = [nbformat.v4.new_output("stream", name="stdout", text="CD 40.656\n"),
             nbformat.v4.new_output("execute_result", data={"text/plain": "Row(34190 faces)"})]
    far = [nbformat.v4.new_output("stream", name="stdout", text="CD 41.000\n"),
           nbformat.v4.new_output("execute_result", data={"text/plain": "Row(30000 faces)"})]
    snapped = outputs._with_stored_numbers(close, stored, outputs.DEFAULT)
    assert [o.get("text") or o["data"]["text/plain"] for o in snapped] == ["CD 40.655\n", "Row(34192 faces)"]
    kept = outputs._with_stored_numbers(far, stored, outputs.DEFAULT)
    assert [o.get("text") or o["data"]["text/plain"] for o in kept] == ["CD 41.000\n", "Row(30000 faces)"]
    stderr = [nbformat.v4.new_output("stream", name="stderr", text="CD 40.656\n")]  # another stream: not paired
    assert outputs._with_stored_numbers(stderr, stored, outputs.DEFAULT)[0]["text"] == "CD 40.656\n"
