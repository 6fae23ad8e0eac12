"""plant.jit.borrowed: views that count no references, for the chain model and the workspace
of the integrator's call (the plant's results bit for bit are the other tests')."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.plant import Plant, chain, default_parameters, kernel
from coflex.plant.jit import borrowed, compiled_only
from numba import njit
from numba.core import ir as numba_ir


@compiled_only
def _fill(rows, value):
    for r in range(rows.shape[0]):
        for c in range(rows.shape[1]):
            rows[r, c] = value + r


@njit
def _through_borrowed(data):
    view = borrowed(data[2:8])
    matrix = view.reshape(2, 3)
    _fill(matrix, 10.0)
    matrix[1] = borrowed(data[:3])  # a row of it, written from another borrowed view
    return view.shape[0], matrix.shape


def test_a_borrowed_view_reads_and_writes_the_callers_memory():
    data = np.arange(10, dtype=np.float64)
    assert _through_borrowed(data) == (6, (2, 3))
    np.testing.assert_array_equal(data, [0, 1, 10, 10, 10, 0, 1, 10, 8, 9])  # data[2] was written first


def test_the_borrowed_chain_model_and_workspace_do_not_reach_python():
    """Their arrays would point at memory nobody owns once the call returns: the functions that
    make them have no Python entry (the plain, counted views do)."""
    packed = Plant(default_parameters())._packed
    with pytest.raises(TypeError, match="called from compiled code only"):
        chain.borrow_chain(packed)
    with pytest.raises(TypeError, match="called from compiled code only"):
        kernel.borrowed_workspace(np.zeros(kernel.workspace_size(2)), np.zeros(11, dtype=np.int64), 2)
    assert chain.unpack(packed).n == 2


@njit
def _workspace_in(buffer, columns, n):
    ws = kernel.borrowed_workspace(buffer, columns, n)
    ws.lower[-1, -1] = 7.0  # the buffer's last entry
    ws.links[0, 0] = 3.0  # its first
    return ws.mass.shape


def test_the_borrowed_workspace_tiles_its_buffer_exactly():
    for modes in (0, 1, 2, 3):
        ndof = 3 + 4 * modes
        buffer = np.zeros(kernel.workspace_size(modes))
        assert _workspace_in(buffer, np.zeros(ndof, dtype=np.int64), modes) == (ndof, ndof)
        assert buffer[-1] == 7.0 and buffer[0] == 3.0 and np.count_nonzero(buffer) == 2
        with pytest.raises(ValueError, match="do not match workspace_size"):
            _workspace_in(np.zeros(kernel.workspace_size(modes) + 1), np.zeros(ndof, dtype=np.int64), modes)


@pytest.mark.parametrize("exponential", [True, False])
def test_the_integrator_returns_a_state_of_its_own_and_refuses_a_scratch_buffer_of_another_size(exponential):
    """advance carves its arrays from the caller's scratch buffer (borrowed): the state it returns
    must be new memory, neither that buffer nor the caller's z and z' (it would point at memory
    nobody owns once the step's buffer is freed), and a buffer that does not fit is refused."""
    from coflex.plant import exponential as ex
    from coflex.plant import integrator

    plant = Plant(default_parameters(exponential_step=exponential))
    plant.step(0.002, np.full(6, 0.5))
    state = plant.get_state()
    chart_ = plant.chart
    ndof = plant.dof
    n = (ndof - 3) // 4
    z, v = state.z.copy(), state.z_rate.copy()
    linear = np.zeros(ex.linear_size(ndof)) if exponential else np.zeros(0)

    def advance(scratch, cache_size=integrator.cache_size(ndof)):
        return integrator.advance(plant._packed, chart_.pivot - 1, float(chart_.branch), float(chart_.second_branch),
                                  z, v, 0.002, 1e-4, np.full(6, 0.5), 1e-6, 1e-8, 1e-6, 10_000,
                                  np.zeros(len(state.counters), dtype=np.int64), np.zeros(kernel.memo_size(ndof)),
                                  linear, np.zeros(cache_size), scratch, np.zeros(ndof, dtype=np.int64))

    scratch = np.zeros(integrator.scratch_size(n))
    z_end, v_end, _, status, _ = advance(scratch)
    assert status == kernel.OK
    assert not np.array_equal(z_end, z)
    for result in (z_end, v_end):
        assert not np.shares_memory(result, scratch) and not np.shares_memory(result, z)
        assert not np.shares_memory(result, v)
    np.testing.assert_array_equal(z, state.z)  # the caller's state untouched
    with pytest.raises(ValueError, match="scratch_size"):
        advance(np.zeros(integrator.scratch_size(n) - 1))
    if exponential:  # the cache of the exponential step alone, without the frictional basis after it
        with pytest.raises(ValueError, match="cache_size"):
            advance(scratch, ex.cache_size(ndof))


def test_the_law_keeps_the_work_buffer_it_allocates_until_law_step_returns():
    """law_step_packed allocates the sample's work buffer and law_step borrows from it. numba
    frees an array after its last use: had the buffer reached law_step only as a borrowed view,
    it would be freed before the call and law_step would write into freed memory. Read from
    numba's typed IR of the function, compiled here afresh, in statement order: the buffer's
    ``del`` comes after the call to law_step."""
    from coflex.controller import law
    from coflex.controller.controller import Controller

    compiled = law.CompiledLaw(Controller().parameters)
    fresh = njit(law.law_step_packed.py_func)
    fresh(0.0, compiled._packed, compiled.state.copy(), np.zeros(law.INPUTS), True, np.zeros(law.OUTPUTS))
    annotation = fresh.overloads[fresh.signatures[0]].type_annotation
    statements = [statement for block in annotation.blocks.values() for statement in block.body]
    callee = next(s.target.name for s in statements
                  if isinstance(s, numba_ir.Assign) and isinstance(s.value, numba_ir.Global) and s.value.name == "law_step")
    call = next(i for i, s in enumerate(statements) if isinstance(s, numba_ir.Assign)
                and isinstance(s.value, numba_ir.Expr) and s.value.op == "call" and s.value.func.name == callee)
    freed = next(i for i, s in enumerate(statements) if isinstance(s, numba_ir.Del) and s.value == "work")
    assert freed > call, "the work buffer is freed before law_step runs"
