"""The co-simulation master: fmpy FMU2Slave instances coupled as a System Structure
Description says, fixed communication step, Gauss-Seidel or Jacobi.

FMI 2.0 rules kept: parameters are set in the instantiated state, before initialization;
connections are propagated in initialization mode (every FMU's outputs are read and the
connected inputs set) before leaving it; communication points are t0 + n h, never a running
sum; inputs are set only between steps; every call's status is checked by :class:`Component`,
whose one error path names the FMU, the call and the time. A failing FMU stops the run with
:class:`CoSimulationError`; the rows recorded so far are kept in its ``result``.

Per communication step the master makes only the FMI calls themselves: doStep, one getReal
per FMU and one setReal per connected pair, through fmi2DoStep / fmi2GetReal / fmi2SetReal
with value-reference and value arrays laid out once (fmpy's FMU2Slave.getReal / setReal
build ctypes arrays and lists on every call). Outputs are read straight into one row of
values, which is copied into a preallocated result table. The steps themselves run in C
(``fmus/native/master_loop.c``, compiled once per machine and cached): the same calls on the
same arrays in the same order as the Python loop beside it, which runs where no C compiler is
found (``native_loop=False`` chooses it).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import re
import shutil
import tempfile
import time
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast
from xml.etree import ElementTree

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave, fmi2Fatal, fmi2Warning
from fmpy.model_description import ModelDescription

from ..plant.testbed import CONTROL_PERIOD

SSD = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription"}
DEFAULT_SSD = Path(__file__).with_name("SystemStructure.ssd")
ORDERINGS = ("gauss-seidel", "jacobi")


class CoSimulationError(RuntimeError):
    """An FMU call failed: ``fmu``, ``call``, ``time``, and the partial ``result``."""

    def __init__(self, fmu: str, call: str, time: float, detail: str, result=None):
        self.fmu, self.call, self.time, self.result = fmu, call, time, result
        super().__init__(f"{fmu}: {call} failed at t = {time:.6f} s: {detail}")


@dataclass(frozen=True)
class Connection:
    start_element: str
    start_connector: str
    end_element: str
    end_connector: str


@dataclass(frozen=True)
class SystemDescription:
    """Components (name -> FMU source) and connections of an SSP system structure."""

    name: str
    components: dict[str, str]
    connections: tuple[Connection, ...]

    @classmethod
    def read(cls, path: Path | str = DEFAULT_SSD) -> SystemDescription:
        root = ElementTree.parse(path).getroot()
        system = _child(root, "ssd:System")
        components = {_attribute(c, "name"): _attribute(c, "source") for c in _child(system, "ssd:Elements")}
        connections = tuple(Connection(_attribute(c, "startElement"), _attribute(c, "startConnector"),
                                       _attribute(c, "endElement"), _attribute(c, "endConnector"))
                            for c in _child(system, "ssd:Connections"))
        return cls(_attribute(system, "name"), components, connections)

    def export_ssp(self, path: Path | str, fmus: dict[str, Path], ssd: Path | str = DEFAULT_SSD) -> Path:
        """An .ssp archive (SystemStructure.ssd plus the FMUs in resources/) for other SSP tools."""
        path = Path(path)
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
            archive.write(ssd, "SystemStructure.ssd")
            for name, source in self.components.items():
                archive.write(fmus[name], source)
        return path


def _child(element: ElementTree.Element, path: str) -> ElementTree.Element:
    """The child an SSD file has there (a system, its elements and connections)."""
    return cast(ElementTree.Element, element.find(path, SSD))


def _attribute(element: ElementTree.Element, name: str) -> str:
    """An attribute the SSD file has (the schema requires names, sources and connectors; coflex's
    connections name the elements at both ends)."""
    return cast(str, element.get(name))


def _cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "coflex" / "fmus"


_HASHED_WHOLE = 1 << 20  # bytes: larger files count by their size and CRC-32, as the bundled Python's do


def content_key(fmu_path: Path | str) -> str:
    """A hash of what an FMU does: every archived file, with the model description's
    per-build GUID and generation date and the compiled kernels (numba's cache of the sources,
    not byte-for-byte reproducible) left out, so rebuilding identical sources hits the same
    cache entry. The Python a standalone FMU carries (``resources/python``, 2 600 files copied
    from installed wheels, 360 MB whose decompression took 2.5 s per FMU) and any file over a
    megabyte enter by their size and the CRC-32 the archive records."""
    digest = hashlib.sha256()
    with zipfile.ZipFile(fmu_path) as archive:
        for entry in sorted(archive.infolist(), key=lambda e: e.filename):
            name = entry.filename
            if "/__pycache__/" in name and name.endswith((".nbi", ".nbc")):
                continue
            digest.update(name.encode())
            if entry.file_size > _HASHED_WHOLE or name.startswith("resources/python/"):
                digest.update(f"{entry.file_size}:{entry.CRC:08x}".encode())
                continue
            data = archive.read(name)
            if name == "modelDescription.xml":
                data = re.sub(rb'(guid|generationDateAndTime)="[^"]*"', b"", data)
            digest.update(data)
    return digest.hexdigest()[:16]


def extracted(fmu_path: Path | str, cache: Path | None = None) -> Path:
    """The FMU unpacked once per content and reused, so that its compiled kernel (numba
    caches next to the sources) survives between runs."""
    fmu_path = Path(fmu_path)
    root = _cache_root() if cache is None else Path(cache)
    target = root / f"{fmu_path.stem}_{content_key(fmu_path)}"
    if (target / "modelDescription.xml").exists():
        return target
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root))
    try:
        extract(str(fmu_path), str(staging))
        try:
            staging.rename(target)
        except OSError:
            if not (target / "modelDescription.xml").exists():  # not another process' copy
                raise
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return target


@dataclass
class Component:
    """One FMU instance with its variables by name. Every call's status is checked here and a
    failure raised by :meth:`_failure`: :meth:`call` for any call through fmpy, and
    :meth:`do_step`, :meth:`get_real`, :meth:`set_real` for the calls of every step."""

    name: str
    fmu_path: Path
    unzipdir: Path
    description: ModelDescription
    slave: FMU2Slave | None = None
    variables: dict = field(default_factory=dict)
    time: float = 0.0
    messages: list = field(default_factory=list)
    callbacks: object = None
    failed: bool = False
    fatal: bool = False

    def instantiate(self) -> None:
        """Load the FMU's library and instantiate it as ``name``, with callbacks whose logger
        keeps the FMU's messages (for error reports)."""
        from fmpy.fmi2 import defaultCallbacks, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

        md = self.description
        self.variables = {v.name: v for v in md.modelVariables}
        self.slave = FMU2Slave(guid=md.guid, unzipDirectory=str(self.unzipdir),
                               modelIdentifier=md.coSimulation.modelIdentifier, instanceName=self.name)

        def log(env, instance, status, category, message):
            text = message.decode(errors="replace") if isinstance(message, bytes) else str(message)
            self.messages.append(text)

        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(log)
        callbacks.allocateMemory = defaultCallbacks.allocateMemory
        callbacks.freeMemory = defaultCallbacks.freeMemory
        self.callbacks = callbacks  # the FMU logs through it until the instance is freed
        self.call("instantiate", False, callbacks, True)

    def free(self, terminate: bool = True) -> None:
        """fmi2Terminate where FMI 2.0 allows it (``terminate`` and no error), then free the
        instance and unload its library.

        After fmi2Fatal no call is allowed at all (FMI 2.0, section 2.1.3), fmi2FreeInstance
        included (an FMU may have nothing left to free): a fatal instance is dropped."""
        if self.slave is None:
            return
        if self.slave.component is not None and not self.fatal:
            if terminate and not self.failed:
                try:
                    self.slave.terminate()
                except Exception as error:  # noqa: BLE001 - the instance is freed anyway
                    self.messages.append(f"terminate: {error}")
            self.slave.freeInstance()
        self.slave = None

    def call(self, function: str, *args):
        """Any FMI call through fmpy's FMU2Slave (``function`` is its method name)."""
        try:
            return getattr(self.slave, function)(*args)
        except Exception as error:  # fmpy raises FMICallException; ctypes errors too
            raise self._failure(function, error) from error

    def _failure(self, call: str, error: Exception) -> CoSimulationError:
        """The one error path: the FMU, the call, the time, the FMU's last log messages."""
        self.failed = True
        self.fatal = self.fatal or getattr(error, "status", None) == fmi2Fatal
        log = "; ".join(self.messages[-5:])
        detail = f"{error}" + (f" (FMU log: {log})" if log else "")
        return CoSimulationError(self.name, call, self.time, detail)

    def set(self, name: str, value) -> None:
        variable = self.variables[name]
        kind = variable.type
        setter = {"Real": "setReal", "Integer": "setInteger", "Boolean": "setBoolean", "String": "setString",
                  "Enumeration": "setInteger"}[kind]
        if kind == "String":
            value = value.decode() if isinstance(value, bytes) else str(value)
        self.call(setter, [variable.valueReference], [value])

    # -- the calls of every communication step, on arrays laid out once --------------------
    def bind(self) -> None:
        """Look up fmi2DoStep / fmi2GetReal / fmi2SetReal in the instance's library, taking
        addresses (value references, values) as plain integers."""
        address = ctypes.c_void_p
        self._fmi2_do_step = self._function("fmi2DoStep", address, ctypes.c_double, ctypes.c_double, ctypes.c_int)
        self._fmi2_get_real = self._function("fmi2GetReal", address, address, ctypes.c_size_t, address)
        self._fmi2_set_real = self._function("fmi2SetReal", address, address, ctypes.c_size_t, address)

    def _function(self, name: str, *argtypes):
        assert self.slave is not None, "bound after instantiate"
        function = self.slave.dll[name]  # a new function object: fmpy's own keeps its argtypes
        function.argtypes = argtypes
        function.restype = ctypes.c_int
        return function

    def do_step(self, time: float, step: float, no_set_state_prior: bool) -> None:
        self.time = time
        assert self.slave is not None, "stepped between instantiate and free"
        status = self._fmi2_do_step(self.slave.component, time, step, no_set_state_prior)
        if status > fmi2Warning:
            raise self._failure("doStep", FMICallException("fmi2DoStep", status))

    def get_real(self, refs: ValueReferences, values_address: int) -> None:
        """fmi2GetReal of ``refs`` into the float64 values at ``values_address``."""
        assert self.slave is not None, "read between instantiate and free"
        status = self._fmi2_get_real(self.slave.component, refs.address, refs.count, values_address)
        if status > fmi2Warning:
            raise self._failure("getReal", FMICallException("fmi2GetReal", status))

    def addresses(self) -> tuple[int, int, int, int]:
        """The instance and its fmi2DoStep, fmi2GetReal, fmi2SetReal as addresses (bound)."""
        assert self.slave is not None, "bound after instantiate"
        functions = (self._fmi2_do_step, self._fmi2_get_real, self._fmi2_set_real)
        do_step, get_real, set_real = (ctypes.cast(f, ctypes.c_void_p).value or 0 for f in functions)
        return int(self.slave.component or 0), do_step, get_real, set_real

    def set_real(self, refs: ValueReferences, values_address: int) -> None:
        """fmi2SetReal of ``refs`` from the float64 values at ``values_address``."""
        assert self.slave is not None, "set between instantiate and free"
        status = self._fmi2_set_real(self.slave.component, refs.address, refs.count, values_address)
        if status > fmi2Warning:
            raise self._failure("setReal", FMICallException("fmi2SetReal", status))


class _NativeComponent(ctypes.Structure):
    """master_loop.c's MasterComponent."""

    _fields_ = [("instance", ctypes.c_void_p), ("do_step", ctypes.c_void_p), ("get_real", ctypes.c_void_p),
                ("set_real", ctypes.c_void_p), ("outputs", ctypes.c_void_p), ("output_count", ctypes.c_size_t),
                ("offset", ctypes.c_size_t), ("first_route", ctypes.c_size_t), ("route_count", ctypes.c_size_t)]


class _NativeRoute(ctypes.Structure):
    """master_loop.c's MasterRoute."""

    _fields_ = [("target", ctypes.c_size_t), ("refs", ctypes.c_void_p), ("count", ctypes.c_size_t),
                ("positions", ctypes.c_void_p), ("buffer", ctypes.c_void_p), ("first", ctypes.c_size_t)]


class _NativeFailure(ctypes.Structure):
    """master_loop.c's MasterFailure."""

    _fields_ = [("component", ctypes.c_size_t), ("call", ctypes.c_int), ("status", ctypes.c_int)]


_STEP_CALLS = (("doStep", "fmi2DoStep"), ("getReal", "fmi2GetReal"), ("setReal", "fmi2SetReal"))


@dataclass
class _NativePlan:
    """master_loop.c's function and arrays for one system; ``routes_kept``: the routes whose
    arrays the addresses point into, alive as long as the plan."""

    advance: Any
    components: ctypes.Array
    routes: ctypes.Array
    routes_kept: list
    failure: _NativeFailure
_native_advance = None


def native_advance():
    """master_loop.c's coflex_master_advance (built and loaded once per process), or None where
    it cannot be built (no C compiler): the master then steps in Python."""
    global _native_advance
    if _native_advance is None:
        from .native import NativeBuildError, build_master_loop

        try:
            function = ctypes.CDLL(str(build_master_loop())).coflex_master_advance
        except (NativeBuildError, OSError):
            _native_advance = False
        else:
            address = ctypes.c_void_p
            function.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_double, ctypes.c_double, ctypes.c_int,
                                 ctypes.c_int, ctypes.c_size_t, address, address, address, ctypes.c_size_t, address,
                                 ctypes.c_long, address]
            function.restype = ctypes.c_long
            _native_advance = function
    return _native_advance or None


class ValueReferences:
    """Value references as the C array fmi2GetReal / fmi2SetReal take."""

    def __init__(self, refs):
        self.refs = tuple(int(r) for r in refs)
        self.count = len(self.refs)
        self._array = (ctypes.c_uint * max(self.count, 1))(*self.refs)  # fmi2ValueReference
        self.address = ctypes.addressof(self._array)


@dataclass
class Route:
    """The inputs of ``target`` fed by one source: the source outputs' positions in the row of
    values, and where the values are handed to setReal from (the row itself where the
    positions are consecutive, else a buffer gathered into before each call)."""

    target: Component
    refs: ValueReferences
    positions: np.ndarray
    buffer: np.ndarray | None
    address: int


class CoSimulation:
    """Two or more FMUs coupled by a system description, stepped with a fixed step."""

    def __init__(self, fmus: Mapping[str, Path | str], system: SystemDescription | None = None,
                 parameters: dict[str, dict] | None = None, step: float = CONTROL_PERIOD,
                 ordering: str = "gauss-seidel", start_time: float = 0.0, cache: Path | None = None,
                 native_loop: bool = True):
        if ordering not in ORDERINGS:
            raise ValueError(f"ordering = {ordering!r}: expected one of {ORDERINGS}")
        if not step > 0.0:
            raise ValueError(f"step = {step!r}: must be > 0 s")
        self.system = SystemDescription.read() if system is None else system
        missing = set(self.system.components) - set(fmus)
        if missing:
            raise ValueError(f"no FMU given for components {sorted(missing)}")
        self.step = float(step)
        self.ordering = ordering
        self.native_loop = native_loop
        self.start_time = float(start_time)
        self.parameters = parameters or {}
        self.components = {}
        for name in self.system.components:
            path = Path(fmus[name])
            unzipdir = extracted(path, cache)
            self.components[name] = Component(name, path, unzipdir, read_model_description(str(unzipdir)))
        for name, values in self.parameters.items():
            if name not in self.components:
                raise ValueError(f"parameters for unknown component {name!r}: components are "
                                 f"{sorted(self.components)}")
            known = {v.name for v in self.components[name].description.modelVariables}
            unknown = set(values) - known
            if unknown:
                raise ValueError(f"{name}: unknown parameters {sorted(unknown)}")
        # the order in which Gauss-Seidel steps the components: sources of the plant's inputs first
        self.order = [n for n in ("Controller", "Plant") if n in self.components] + \
            [n for n in self.components if n not in ("Controller", "Plant")]
        self.recorded = [(c, v.name) for c in self.order for v in self.components[c].description.modelVariables
                         if v.causality == "output" and v.type == "Real"]
        self.n = 0
        # the latest values read (time, then every component's recorded outputs, as in a
        # result row), and the result table the rows are copied into
        self._values = np.zeros(1 + len(self.recorded))
        self._table = np.zeros((0, len(self._values)))
        self._count = 0
        self._instantiated = False
        self._checkpointed = False
        self._native: _NativePlan | None = None  # master_loop.c's plan, made with the Python loop's (_plan)
        #: seconds of the last :meth:`run`: ``initialize`` (instantiation, parameters,
        #: initialization mode: the FMUs' cold start) and ``advance`` (the stepping alone)
        self.times: dict[str, float] = {"initialize": 0.0, "advance": 0.0}

    @property
    def rows(self) -> list[tuple]:
        """The recorded rows (time, then every recorded output), oldest first."""
        return [tuple(row) for row in self._table[:self._count].tolist()]

    # -- life cycle ---------------------------------------------------------------------
    def initialize(self) -> None:
        for name, c in self.components.items():
            c.instantiate()
            c.bind()
            c.call("setupExperiment", None, self.start_time)
            for key, value in self.parameters.get(name, {}).items():
                c.set(key, value)
        self._plan()
        for c in self.components.values():
            c.call("enterInitializationMode")
        self._propagate(self.components)  # connections before leaving initialization mode
        for c in self.components.values():
            c.call("exitInitializationMode")
        self._propagate(self.order)
        self._instantiated = True
        self.n = 0
        self._count = 0
        self._record()

    def terminate(self) -> None:
        """fmi2Terminate where FMI 2.0 allows it (not after an error), then free every instance."""
        for c in self.components.values():
            c.free(terminate=self._instantiated)
        self._instantiated = False
        self._native = None  # its function pointers are into the libraries just unloaded

    # -- stepping -------------------------------------------------------------------------
    @property
    def native(self) -> bool:
        """Whether the communication steps run in master_loop.c (after initialization)."""
        return self._native is not None

    @property
    def time(self) -> float:
        return self.start_time + self.n * self.step

    def _plan(self) -> None:
        """Per component: the value references of its recorded outputs and where they sit in
        the row of values, and for each connection from it, the position of the source there
        and the target."""
        self._recorded_refs = {}
        self._addresses = {}
        self._routes = {}
        base = self._values.ctypes.data
        itemsize = self._values.itemsize
        start = 1  # after the time
        for name in self.order:
            c = self.components[name]
            names = [v for comp, v in self.recorded if comp == name]
            self._recorded_refs[name] = ValueReferences(c.variables[n].valueReference for n in names)
            self._addresses[name] = base + start * itemsize
            position = {n: start + i for i, n in enumerate(names)}
            grouped: dict[str, tuple[list, list]] = {}
            for connection in self.system.connections:
                if connection.start_element != name:
                    continue
                target = self.components[connection.end_element]
                positions, refs = grouped.setdefault(connection.end_element, ([], []))
                positions.append(position[connection.start_connector])
                refs.append(target.variables[connection.end_connector].valueReference)
            routes = []
            for end, (positions, refs) in grouped.items():
                index = np.array(positions, dtype=np.intp)
                buffer: np.ndarray | None
                if np.all(np.diff(index) == 1):  # consecutive: setReal from the row itself
                    buffer = None
                    address = base + int(index[0]) * itemsize
                else:
                    buffer = np.zeros(len(index))
                    address = buffer.ctypes.data
                routes.append(Route(self.components[end], ValueReferences(refs), index, buffer, address))
            self._routes[name] = routes
            start += len(names)
        self._native = self._native_plan() if self.native_loop else None

    def _native_plan(self) -> _NativePlan | None:
        """The components in order and their routes as master_loop.c's arrays (None where the
        loop cannot be built: the Python loop steps)."""
        advance = native_advance()
        if advance is None:
            return None
        index = {name: i for i, name in enumerate(self.order)}
        components = (_NativeComponent * len(self.order))()
        routes = [route for name in self.order for route in self._routes[name]]
        native_routes = (_NativeRoute * max(1, len(routes)))()
        itemsize = self._values.itemsize
        base = self._values.ctypes.data
        first = 0
        for i, name in enumerate(self.order):
            c = self.components[name]
            instance, do_step, get_real, set_real = c.addresses()
            refs = self._recorded_refs[name]
            components[i] = _NativeComponent(instance, do_step, get_real, set_real, refs.address, refs.count,
                                             (self._addresses[name] - base) // itemsize, first,
                                             len(self._routes[name]))
            first += len(self._routes[name])
        for r, route in enumerate(routes):
            buffer = route.buffer
            native_routes[r] = _NativeRoute(index[route.target.name], route.refs.address, route.refs.count,
                                            route.positions.ctypes.data, 0 if buffer is None else buffer.ctypes.data,
                                            (route.address - base) // itemsize if buffer is None else 0)
        # the arrays the addresses point into live as long as the plan
        return _NativePlan(advance, components, native_routes, routes, _NativeFailure())

    def _propagate(self, sources) -> None:
        """Read the outputs of ``sources`` (one getReal each) and set every input they feed."""
        for name in sources:
            self._propagate_from(self.components[name])

    def _propagate_from(self, component: Component) -> None:
        name = component.name
        component.get_real(self._recorded_refs[name], self._addresses[name])
        for route in self._routes[name]:
            if route.buffer is not None:
                np.take(self._values, route.positions, out=route.buffer)
            route.target.set_real(route.refs, route.address)

    def _record(self) -> None:
        """A result row: the time and the outputs last read by :meth:`_propagate` (every
        component is read each step)."""
        self._reserve(self._count + 1)
        self._values[0] = self.time
        self._table[self._count] = self._values
        self._count += 1

    def _reserve(self, rows: int) -> None:
        if rows > len(self._table):
            table = np.zeros((max(rows, 2 * len(self._table)), len(self._values)))
            table[:self._count] = self._table[:self._count]
            self._table = table

    def advance(self, steps: int, progress=None) -> None:
        """Take ``steps`` communication steps, recording every output at every point."""
        self._reserve(self._count + steps)
        if self._native is not None:
            self._advance_native(steps, progress)
            return
        components = [self.components[name] for name in self.order]
        gauss_seidel = self.ordering == "gauss-seidel"
        # noSetFMUStatePriorToCurrentPoint: only promised while no checkpoint was taken
        no_set_state_prior = not self._checkpointed
        step = self.step
        for _ in range(steps):
            t = self.time
            if gauss_seidel:
                for c in components:
                    c.do_step(t, step, no_set_state_prior)
                    self._propagate_from(c)
            else:
                for c in components:
                    c.do_step(t, step, no_set_state_prior)
                for c in components:
                    self._propagate_from(c)
            self.n += 1
            t = self.time
            for c in components:
                c.time = t
            self._record()
            if progress is not None:
                progress.update(1)

    def _advance_native(self, steps: int, progress) -> None:
        """:meth:`advance` by master_loop.c, in chunks where a progress bar shows them; a failed
        call raises as the Python loop's would, the steps before it recorded."""
        assert self._native is not None, "stepped natively only with a plan"
        plan = self._native
        failure = plan.failure
        order = [self.components[name] for name in self.order]
        jacobi = self.ordering == "jacobi"
        no_set_state_prior = not self._checkpointed
        # the bar moves every 0.1 s simulated; without one, chunks of 2 s let an interrupt land between them
        chunk = max(1, round((2.0 if progress is None else 0.1) / self.step))
        left = steps
        while left > 0:
            count = min(chunk, left)
            done = plan.advance(count, self.n, self.start_time, self.step, jacobi, no_set_state_prior, len(order),
                                ctypes.addressof(plan.components), ctypes.addressof(plan.routes), self._values.ctypes.data,
                                len(self._values), self._table.ctypes.data, self._count, ctypes.byref(failure))
            self.n += done
            self._count += done
            left -= done
            t = self.time
            for c in order:
                c.time = t
            if progress is not None:
                progress.update(done)
            if done < count:
                call, function = _STEP_CALLS[failure.call]
                raise order[failure.component]._failure(call, FMICallException(function, failure.status))

    def run(self, stop_time: float, progress: bool = False) -> Result:
        """Initialize (if needed) and run to ``stop_time``; partial results stay on failure.
        How long each part took: :attr:`times`."""
        self.times = {"initialize": 0.0, "advance": 0.0}
        started = time.perf_counter()
        try:
            if not self._instantiated:
                self.initialize()
        except CoSimulationError as error:
            error.result = self.result()
            raise
        finally:
            self.times["initialize"] = time.perf_counter() - started
        steps = round((stop_time - self.time) / self.step)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=steps, unit="step", desc="co-simulation", leave=False)
        started = time.perf_counter()
        try:
            self.advance(steps, bar)
        except CoSimulationError as error:
            error.result = self.result()
            raise
        finally:
            self.times["advance"] = time.perf_counter() - started
            if bar is not None:
                bar.close()
        return self.result()

    # -- checkpoints ----------------------------------------------------------------------
    def checkpoint(self) -> dict:
        """Every FMU's serialized state, the communication point and the rows so far."""
        states = {}
        self._checkpointed = True
        for name, c in self.components.items():
            state = c.call("getFMUstate")
            states[name] = bytes(c.call("serializeFMUstate", state))
            c.call("freeFMUstate", state)
        return {"n": self.n, "states": states, "rows": self._table[:self._count].copy()}

    def restore(self, checkpoint: dict) -> None:
        """Go back (or branch) to a checkpoint of this same system."""
        for name, c in self.components.items():
            state = c.call("deSerializeFMUstate", checkpoint["states"][name])
            c.call("setFMUstate", state)
            c.call("freeFMUstate", state)
        self.n = checkpoint["n"]
        rows = np.asarray(checkpoint["rows"], dtype=np.float64).reshape(-1, len(self._values))
        self._count = 0
        self._reserve(len(rows))
        self._table[:len(rows)] = rows
        self._count = len(rows)
        for c in self.components.values():
            c.time = self.time
        self._propagate(self.order)

    # -- results --------------------------------------------------------------------------
    def result(self) -> Result:
        names = ["time"] + [f"{c}.{v}" for c, v in self.recorded]
        # every column is float64: the rows of the 2-D table are the records of the structured one
        table = self._table[:self._count].copy().view([(n, np.float64) for n in names])[:, 0]
        metadata = {
            "step": self.step, "ordering": self.ordering, "start_time": self.start_time,
            "stop_time": self.time,
            "fmus": {n: {"guid": c.description.guid, "path": str(c.fmu_path),
                         "generationTool": c.description.generationTool} for n, c in self.components.items()},
            "parameters": self.parameters,
        }
        return Result(table, metadata)


def write_table_csv(path: Path, table: np.ndarray) -> Path:
    """A structured array as CSV: a header of its field names, every value to 17 digits."""
    names = table.dtype.names
    if names is None:
        raise TypeError(f"a structured array expected, not one of dtype {table.dtype}")
    values = np.column_stack([table[n] for n in names]) if len(table) else np.zeros((0, len(names)))
    np.savetxt(path, values, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
    return path


@dataclass
class Result:
    """One row per communication point (structured array like fmpy's) and its metadata."""

    table: np.ndarray
    metadata: dict

    def write(self, stem: Path | str) -> tuple[Path, Path]:
        """``stem``.csv and ``stem``.json (metadata with package versions)."""
        import fmpy
        import numpy

        stem = Path(stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        csv = write_table_csv(stem.parent / f"{stem.name}.csv", self.table)
        meta = dict(self.metadata)
        meta["versions"] = {"fmpy": fmpy.__version__, "numpy": numpy.__version__}
        meta["rows"] = len(self.table)
        path = stem.parent / f"{stem.name}.json"
        path.write_text(json.dumps(meta, indent=2, default=str))
        return csv, path
