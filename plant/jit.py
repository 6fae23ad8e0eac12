"""numba's decorator for the kernels that only compiled code calls.

numba writes a Python wrapper for every function it compiles, which unboxes each argument
from Python objects. For a function of the chain model or the workspace (nested tuples of
some twenty arrays) that wrapper is most of its compile time, about 0.45 s each (a caller and
a callee of the chain model compile in 1.05 s, in 0.60 s without the callee's wrapper), and
the kernels have some fifty such functions. A function called only from other kernels needs
none. Without it numba's own dispatcher would crash the interpreter on a call from Python, so
:class:`CompiledOnly` raises a TypeError there instead.
"""

from __future__ import annotations

from numba import njit
from numba.core.registry import CPUDispatcher


class CompiledOnly(CPUDispatcher):
    """A kernel without a Python wrapper: callable from compiled code only."""

    def __call__(self, *args, **kwargs):
        function = self.py_func
        raise TypeError(f"{function.__module__}.{function.__qualname__} is called from compiled code only "
                        "(it has no Python wrapper: plant.jit)")


def compiled_only(function):
    """``njit(cache=True)`` without the Python wrapper (the module's docstring)."""
    dispatcher = njit(cache=True, no_cpython_wrapper=True)(function)
    dispatcher.__class__ = CompiledOnly
    return dispatcher
