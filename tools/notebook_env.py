"""The environment the notebooks run in whenever their printed outputs are stored or checked.

nbval compares the printed numbers with the stored outputs (to a unit of the last printed digit, by
``notebooks/conftest.py``), and the last digits of some printed metrics depend on the number of threads (the order of
floating-point sums) and on the vector width of torch's, MKL's and oneDNN's kernels, which each library picks per
processor. So the notebooks run on one thread and with the same x86 kernels on every CPU; MKL keeps to one code path
on processors of every vendor only in its COMPATIBLE mode (on AMD it ignores ``MKL_CBWR=AVX2``).

The one definition, read by ``tools/run_notebooks.py`` (which stores the outputs), ``tools/build_site.py`` and the
Makefile (``make test``, ``make site``); run as a script it prints the shell form the Makefile uses:

    python3 tools/notebook_env.py          # OMP_NUM_THREADS=1 ATEN_CPU_CAPABILITY=avx2 ...
"""

NOTEBOOK_ENV = {"OMP_NUM_THREADS": "1", "ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "COMPATIBLE",
                "ONEDNN_MAX_CPU_ISA": "AVX2"}


def shell_assignments() -> str:
    """``NOTEBOOK_ENV`` as ``NAME=value`` words, to put in front of a shell command."""
    return " ".join(f"{name}={value}" for name, value in NOTEBOOK_ENV.items())


if __name__ == "__main__":
    print(shell_assignments())
