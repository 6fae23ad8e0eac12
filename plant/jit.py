"""numba's decorator for the kernels that only compiled code calls, and its reference counts.

numba writes a Python wrapper for every function it compiles, which unboxes each argument
from Python objects. For a function of the chain model or the workspace (nested tuples of
some twenty arrays) that wrapper is most of its compile time, about 0.45 s each (a caller and
a callee of the chain model compile in 1.05 s, in 0.60 s without the callee's wrapper), and
the kernels have some fifty such functions. A function called only from other kernels needs
none. Without it numba's own dispatcher would crash the interpreter on a call from Python, so
:class:`CompiledOnly` raises a TypeError there instead.

numba counts the references to every array it handles with atomic operations (``lock inc``
on x86-64): a call counts one for each array it is given, each array in a named tuple
included. The plant's step counted about 3 000 (1 537 increfs and as many decrefs), on the
project's 2-core virtual machine a quarter to a third of the step (57-65 against 42-43 us, the
same arithmetic). Most of them were not needed anywhere: the chain model and the workspace live
for one call of the integrator, and each of their arrays is a view of an array the caller holds
throughout it. :func:`borrowed` makes such a view count no references at all, in any process and
any thread: the integrator and the packed law borrow theirs, and about 70 increfs per plant step
remain (docs/benchmarks.md).

Atomic counts are only needed where two threads may count references to one array at once (a
numba-owned array passed to compiled code in two threads). In a process whose numba code runs in
one thread only (an FMU's worker process, ``coflex run``), the environment variable
``COFLEX_NUMBA_REFCOUNTS=single-thread`` makes the rest plain increments:
:func:`use_single_thread_refcounts`, applied at import before numba's runtime starts.
"""

from __future__ import annotations

import os

import numpy as np
from numba import njit, typeof, types
from numba.core import cgutils
from numba.core.registry import CPUDispatcher
from numba.extending import intrinsic

REFCOUNTS_VARIABLE = "COFLEX_NUMBA_REFCOUNTS"
REFCOUNTS = ("atomic", "single-thread")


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


@intrinsic
def borrowed(typingctx, array):
    """A view of ``array`` (compiled code only) that counts no references: it has no memory
    owner of its own (numba's meminfo is null), so handing it to a function or taking views of
    it costs no atomic operation. Valid only while ``array``'s memory is alive: for the views
    of an array the compiled call was given, which its caller holds until the call returns.
    Not for an array the compiled code allocated itself: numba frees that after its last use,
    which ``borrowed(array)`` may be (pass the array itself to the callee that borrows from
    it). Never returned to Python (numpy would get memory nobody owns)."""
    if not isinstance(array, types.Array):
        return None

    def codegen(context, builder, signature, args):
        source = context.make_array(array)(context, builder, value=args[0])
        view = context.make_array(array)(context, builder)
        for name in ("nitems", "itemsize", "data", "shape", "strides"):
            setattr(view, name, getattr(source, name))
        view.meminfo = cgutils.get_null_value(view.meminfo.type)
        view.parent = cgutils.get_null_value(view.parent.type)
        return view._getvalue()

    return array(array), codegen


def writable_vector(value, size: int, at_least: bool = False) -> bool:
    """Whether ``value`` is a vector compiled code may write ``size`` float64 into (numba checks
    no bounds): a C-contiguous, writable float64 ndarray of exactly ``size`` entries, or of at
    least ``size`` with ``at_least``. The caller raises its own error, :func:`vector_problem`'s text."""
    return (type(value) is np.ndarray and value.dtype == np.float64 and value.ndim == 1
            and (value.shape[0] >= size if at_least else value.shape[0] == size)
            and value.flags.c_contiguous and value.flags.writeable)


def vector_problem(value, size: int, name: str, at_least: bool = False) -> str:
    """The message for a ``value`` that :func:`writable_vector` refuses."""
    shape = getattr(value, "shape", type(value).__name__)
    return f"{name} of {shape}: expected a writable float64 vector of {'at least ' if at_least else ''}{size}"


def load(dispatcher, *arguments) -> None:
    """``dispatcher``'s compiled code for these arguments' types, loaded now (from numba's
    cache, else compiled): the first real call then costs what the others do."""
    dispatcher.compile(tuple(typeof(a) for a in arguments))


def use_single_thread_refcounts() -> bool:
    """numba's reference counts as plain (non-atomic) increments and decrements, for a process
    whose compiled code runs in one thread only; True where that took effect. It must come
    before numba's runtime starts (its first compiled or cached function): False after that,
    and False where numba's runtime is not built as this expects (the counts stay atomic)."""
    from llvmlite import ir
    from numba.core.runtime import nrtdynmod
    from numba.core.runtime.nrt import rtsys

    define = getattr(nrtdynmod, "_define_atomic_inc_dec", None)
    word = getattr(nrtdynmod, "_word_type", None)
    if getattr(define, "single_thread", False):  # already, the runtime started with it or not yet
        return True
    if rtsys._init or define is None or word is None:
        return False

    def define_plain(module, op, ordering):  # numba's signature; the new count returned, as its atomic one
        function = ir.Function(module, ir.FunctionType(word, [word.as_pointer()]), name=f"nrt_atomic_{op}")
        [pointer] = function.args
        builder = ir.IRBuilder(function.append_basic_block())
        count = getattr(builder, op)(builder.load(pointer), ir.Constant(word, 1))
        builder.store(count, pointer)
        builder.ret(count)
        return function

    define_plain.single_thread = True  # type: ignore[attr-defined]
    nrtdynmod._define_atomic_inc_dec = define_plain
    return True


def _refcounts_from_environment() -> None:
    """:data:`REFCOUNTS_VARIABLE` applied (unset or ``atomic``: numba's own counts)."""
    value = os.environ.get(REFCOUNTS_VARIABLE, "")
    if value not in ("", *REFCOUNTS):
        raise ValueError(f"{REFCOUNTS_VARIABLE}={value!r}: expected one of {REFCOUNTS}")
    if value == "single-thread":
        use_single_thread_refcounts()


_refcounts_from_environment()
