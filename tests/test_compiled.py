"""kb.compiled: kernels compile lazily, and still work where no cache can be written."""

from __future__ import annotations

import numba
import numpy as np

from kb.compiled import inline, kernel


def test_kernel_compiles_on_first_call():
    @kernel
    def total(values):
        result = 0
        for value in values:
            result += value
        return result

    assert total.python(np.arange(4)) == 6
    assert total(np.arange(5)) == 10


def test_kernel_without_any_writable_cache_location(monkeypatch):
    real_njit = numba.njit

    def njit(*args, cache=False, **options):
        if cache:  # what numba raises when neither __pycache__ nor a user cache is writable
            raise RuntimeError("cannot cache function 'twice': no locator available for file 'x'")
        return real_njit(*args, **options)

    monkeypatch.setattr(numba, "njit", njit)

    @kernel
    def twice(value):
        return 2 * value

    assert twice(21) == 42


def test_importing_the_numeric_modules_does_not_import_numba():
    # Commands and requests that never decode a map must not pay numba's start-up.
    import subprocess
    import sys

    from tests.conftest import REPOSITORY

    code = "import sys, kb.mapping.octomap, kb.mapping.grid, server.cli; print('numba' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=REPOSITORY, check=True)
    assert done.stdout.strip() == "False"


@inline
def _square(value):
    return value * value


@kernel
def _sum_of_squares(values):
    total = 0
    for value in values:
        total += _square(value)
    return total


def test_an_inline_helper_is_compiled_into_the_kernel_and_stays_plain_python():
    assert _sum_of_squares(np.arange(4)) == 14
    assert _square(3) == 9 and not hasattr(_square, "py_func")  # the module keeps the function
