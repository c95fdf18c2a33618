"""Compiled kernels for the few loops that cannot be numpy: one decorator, :func:`kernel`
(and :func:`inline` for the small functions kernels share).

A kernel is compiled by numba in nopython mode on its first call, not at import, so
that importing ``kb`` (and every command that never decodes a map) stays fast. The
machine code is cached on disk: numba writes it to ``__pycache__`` beside the module,
or, when that is not writable (an installed package in a read-only prefix), to the
user's cache directory (``$NUMBA_CACHE_DIR`` or ``~/.cache``). When no cache location is
writable at all, numba refuses ``cache=True``; the kernel is then compiled in memory on
every process start (about a second per kernel) rather than failing.

Kernels must check every index they use themselves: numba does not bounds-check.
"""

from __future__ import annotations

import functools
import threading
import types


def kernel(function):
    """Decorate a function to be compiled by numba on first call (and cached on disk)."""
    compiled = None
    lock = threading.Lock()  # the service decodes in several threads

    @functools.wraps(function)
    def call(*args):
        nonlocal compiled
        if compiled is None:
            with lock:
                if compiled is None:
                    compiled = _compile(function)
        return compiled(*args)

    call.python = function  # the plain Python version, for reading and debugging
    return call


def inline(function):
    """Decorate a small function that kernels call: it is compiled into each kernel that
    names it (numba's ``inline='always'``), and stays a plain function for Python."""
    function.inline_into_kernels = True
    return function


def _compile(function):
    import numba

    helpers = {name: value for name, value in function.__globals__.items()
               if getattr(value, "inline_into_kernels", False)}
    if helpers:
        # The kernel sees each helper as a numba function; the module keeps the plain one.
        namespace = dict(function.__globals__)
        namespace.update({name: numba.njit(inline="always")(helper)
                          for name, helper in helpers.items()})
        function = functools.update_wrapper(
            types.FunctionType(function.__code__, namespace, function.__name__,
                               function.__defaults__, function.__closure__), function)
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:  # "cannot cache function ...: no locator available for file ..."
        return numba.njit(cache=False, nogil=True)(function)
