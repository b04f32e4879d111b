"""What every controller is: explicit state in, torque and new state out.

A controller object holds its arm model (which may differ from the plant's: model
mismatch) and its validated parameters, and nothing that changes.  Its evolving state
(integrated torque, estimates, the previous measurement) *and its per-run constants*
(gains broadcast to (B, n), exp(−ωT) factors, an inertia taken at q0) live in an
immutable state object that :meth:`Controller.initial_state` builds and that the
simulator owns and passes back in at every control period.

All arrays carry a leading batch axis B (B = 1 for a single simulation), so the same
mathematics serves the single-scenario simulator and the batched engine: ``q``, ``q̇``,
``q_d``, ``q̇_d``, ``q̈_d`` and the returned torque are (B, n) even for one run.  The
controller sees only the measured q, q̇, the time and its reference; anything else (the
acceleration, the fault factors, the disturbance) it estimates.

Gains are declared once, with their range, by :func:`gain`::

    @dataclass(frozen=True)
    class MyParams(ControllerParams):
        kp: float = gain(100.0, ">0")     # 1/s², validated, per joint, batchable
        kd: float = gain(20.0, ">0")      # 1/s

A gain is a scalar (all joints) or one value per joint; :meth:`ControllerParams.stack`
turns the gains of a batch of scenarios into (B, n) arrays.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import math
import re
import warnings
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from typing import Any, ClassVar, NamedTuple

import numpy as np

from .. import bus as S
from ..dynamics import arm_kernel
from ..errors import DimensionError, ParameterError, UnknownNameError
from ..jit import bind
from ..signals import as_joint_array

__all__ = ["Bound", "CompiledController", "CompiledState", "Controller", "ControllerParams", "NAMERS",
           "SlotDiagnostics", "StepOutput", "controller_rows", "gain", "gravity_batch", "joint_constant", "sat"]


_MINUS_ONE, _ONE = np.array(-1.0), np.array(1.0)


def sat(x: np.ndarray, width: np.ndarray) -> np.ndarray:
    """The saturation function of eq. (14): x/δ inside |x| <= δ, sign(x) outside."""
    # min(max(·, −1), 1) is what np.clip computes (NaN included), without its
    # Python-level dispatch, which costs more than the arithmetic on small arrays.
    return np.minimum(np.maximum(x / width, _MINUS_ONE), _ONE)


def joint_constant(value, B: int, n: int) -> np.ndarray:
    """A gain (scalar, (n,) or (B, n)) as a new, writable, contiguous (B, n) float array
    (always the same array type, so a kernel compiles once for it)."""
    return np.array(np.broadcast_to(np.asarray(value, dtype=float), (B, n)), dtype=float, order="C")


def gravity_batch(arm, q: np.ndarray) -> np.ndarray:
    """G(q) of eq. (1) for B configurations: q of shape (B, n) -> (B, n), N·m.

    RNEA with zero velocity and acceleration is the gravity torque (friction is zero at
    rest).  ``arm.gravity_torque`` takes one configuration; this takes a batch.
    """
    z = np.zeros_like(q, dtype=float)
    return arm.rnea_batch(q, z, z)


# ----------------------------------------------------------------------------- gains
class _Rule(NamedTuple):
    """A closed or open interval lo (<, <=) x (<, <=) hi, with its text for messages."""

    lo: float
    lo_closed: bool
    hi: float
    hi_closed: bool
    text: str

    def holds_scalar(self, x: float) -> bool:
        ok_lo = (x >= self.lo) if self.lo_closed else (x > self.lo)
        ok_hi = (x <= self.hi) if self.hi_closed else (x < self.hi)
        return ok_lo and ok_hi

    def holds(self, x: np.ndarray) -> bool:
        ok_lo = (x >= self.lo) if self.lo_closed else (x > self.lo)
        ok_hi = (x <= self.hi) if self.hi_closed else (x < self.hi)
        return bool(np.all(ok_lo & ok_hi))


_CMP = re.compile(r"^\s*(>=|<=|>|<)\s*([-+]?[0-9.eE+-]+|[-+]?inf)\s*$")
_INTERVAL = re.compile(r"^\s*([\[(])\s*([-+]?[0-9.eE+-]+|[-+]?inf)\s*,\s*([-+]?[0-9.eE+-]+|[-+]?inf)\s*([\])])\s*$")


def _parse_rule(rule: str) -> _Rule:
    """``">0"``, ``">=0"``, ``"<0"``, ``"<=1"``, ``"finite"`` or an interval ``"(0, 1]"``."""
    if not isinstance(rule, str):
        raise ParameterError(f"a gain rule must be a string such as '>0' or '(0, 1]', got {rule!r}")
    if rule.strip() == "finite":
        return _Rule(-math.inf, True, math.inf, True, "a finite number")
    m = _CMP.match(rule)
    try:
        if m:
            op, b = m.group(1), float(m.group(2))
            text = f"{op} {m.group(2)}"
            if op[0] == ">":
                return _Rule(b, op == ">=", math.inf, True, text)
            return _Rule(-math.inf, True, b, op == "<=", text)
        m = _INTERVAL.match(rule)
        if m:
            lo, hi = float(m.group(2)), float(m.group(3))
            if lo < hi:
                return _Rule(lo, m.group(1) == "[", hi, m.group(4) == "]",
                             f"in {m.group(1)}{m.group(2)}, {m.group(3)}{m.group(4)}")
    except ValueError:
        pass
    raise ParameterError(f"gain rule {rule!r} is not understood; use '>0', '>=0', '<0', '<=0', 'finite' "
                         f"or an interval such as '(0, 1]'")


_RULES_OF_TUPLES = {"_positive": ">0", "_nonnegative": ">=0", "_negative": "<0"}


def gain(default: Any, rule: str = ">0", *, finite: bool = True, optional: bool = False, doc: str = "",
         tune: tuple[float, float] | bool | None = None) -> Any:
    """Declare a per-joint gain field of a :class:`ControllerParams` dataclass.

    ``default``: a number or one number per joint (lists become tuples: dataclass
    defaults must be immutable).  ``rule``: the allowed range, ``">0"``, ``">=0"``,
    ``"<0"``, ``"<=0"``, ``"finite"`` or an interval such as ``"(0, 1]"``.  ``finite``:
    refuse ±inf (False admits it where the rule does, e.g. a filter bandwidth of inf
    meaning "no filter").  ``optional``: None is allowed and means "derived by the
    controller" (e.g. an inertia taken from M(q0)).  NaN is always refused.  ``tune``:
    the range ``(lo, hi)`` ``dsmc-pin tune`` searches (log-uniform when lo > 0, else
    uniform; both ends must satisfy ``rule``), ``False`` for a gain never tuned (a
    clamp, a sensor setting), None (default) for undeclared: the tuner then derives a
    range from the default (``dsmc_pin.campaigns.tune``).

    The field is validated at construction, broadcast to n joints by
    :meth:`ControllerParams.for_joints` and stacked to (B, n) by
    :meth:`ControllerParams.stack`, without being listed anywhere else.
    """
    parsed = _parse_rule(rule)
    if isinstance(default, (list, np.ndarray)):
        default = tuple(np.asarray(default, dtype=float).tolist())
    if tune is not None and tune is not False:
        ok = isinstance(tune, tuple) and len(tune) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in tune)
        if not ok or not tune[0] < tune[1]:  # type: ignore[index]
            raise ParameterError(f"gain tune range must be (lo, hi) with finite lo < hi, or False, got {tune!r}")
        if not parsed.holds(np.asarray(tune, dtype=float)):
            raise ParameterError(f"gain tune range {tune!r} leaves the gain's rule ({parsed.text})")
        tune = (float(tune[0]), float(tune[1]))  # type: ignore[index]
    return dataclasses.field(default=default, metadata={"gain": parsed, "finite": bool(finite),
                                                        "optional": bool(optional), "doc": doc, "tune": tune})


class SlotDiagnostics(Mapping):
    """Diagnostics that are slots of one array: ``d[name]`` is ``array[index[name]]``, a
    (B, n) view.  A compiled controller keeps its state and diagnostics in one (S, B, n)
    array; this mapping names its slots without building a dict of views every period
    (the recorder stores the slots it needs in one copy)."""

    __slots__ = ("array", "index")

    def __init__(self, array: np.ndarray, index: Mapping[str, int]):
        self.array, self.index = array, index

    def __getitem__(self, name: str) -> np.ndarray:
        return self.array[self.index[name]]

    def __iter__(self) -> Iterator[str]:
        return iter(self.index)

    def __len__(self) -> int:
        return len(self.index)


class StepOutput(NamedTuple):
    """What :meth:`Controller.step` returns."""

    tau: np.ndarray          # (B, n) commanded torque for the next control period, N·m
    state: Any               # the controller's new state
    diagnostics: Mapping     # name -> (B, n): sliding variables, estimates (a dict, or SlotDiagnostics)


@dataclasses.dataclass(frozen=True)
class ControllerParams:
    """Base of the frozen, validated parameter sets.

    Per-joint gains are declared with :func:`gain` (the range next to the default).  The
    older class attributes ``_positive`` (> 0), ``_nonnegative`` (>= 0) and ``_negative``
    (< 0), tuples of field names, keep working.  Scalars broadcast to all joints;
    :meth:`for_joints` returns a copy whose gains are arrays of shape (n,) (or (B, n)
    after :meth:`stack`).
    """

    _positive: ClassVar[tuple[str, ...]] = ()
    _nonnegative: ClassVar[tuple[str, ...]] = ()
    _negative: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        for name, (rule, finite, optional) in self._gain_rules().items():
            raw = getattr(self, name)
            if raw is None and optional:
                continue
            if type(raw) is float or type(raw) is int:       # the common case, without numpy
                if math.isnan(raw) or (finite and math.isinf(raw)):
                    raise ParameterError(f"{type(self).__name__}.{name} must be finite, got {raw!r}")
                if not rule.holds_scalar(float(raw)):
                    raise ParameterError(f"{type(self).__name__}.{name} must be {rule.text}, got {raw!r}")
                continue
            try:
                if isinstance(raw, (bool, str)) or (isinstance(raw, (list, tuple))
                                                    and any(isinstance(x, (bool, str)) for x in raw)):
                    raise TypeError
                value = np.asarray(raw, dtype=float)
            except (TypeError, ValueError):
                raise ParameterError(f"{type(self).__name__}.{name} must be a number or one number per joint, "
                                     f"got {raw!r}") from None
            if value.ndim > 2:
                raise DimensionError(f"{type(self).__name__}.{name} must be a number, one per joint, or (B, n) "
                                     f"for a batch; got shape {value.shape}")
            bad = np.isnan(value) if not finite else ~np.isfinite(value)
            if np.any(bad):
                raise ParameterError(f"{type(self).__name__}.{name} must be finite, got {raw!r}")
            if not rule.holds(value):
                raise ParameterError(f"{type(self).__name__}.{name} must be {rule.text}, got {raw!r}")

    @classmethod
    def _gain_rules(cls) -> dict[str, tuple[_Rule, bool, bool]]:
        """Every per-joint gain with (rule, finite, optional): declared by :func:`gain` or
        listed in the legacy tuples (worked out once per class)."""
        cached = cls.__dict__.get("_rules_cache")
        if cached is not None:
            return cached
        rules = cls._collect_rules()
        cls._rules_cache = rules                # type: ignore[attr-defined]
        return rules

    @classmethod
    def _collect_rules(cls) -> dict[str, tuple[_Rule, bool, bool]]:
        rules: dict[str, tuple[_Rule, bool, bool]] = {}
        for f in dataclasses.fields(cls):
            if "gain" in f.metadata:
                rules[f.name] = (f.metadata["gain"], f.metadata["finite"], f.metadata["optional"])
        for attr, text in _RULES_OF_TUPLES.items():
            for name in getattr(cls, attr):
                rules.setdefault(name, (_parse_rule(text), True, False))
        return rules

    @classmethod
    def tunable_gains(cls) -> dict[str, tuple[float, float]]:
        """The gains declared with a tuning range (``gain(..., tune=(lo, hi))``): name -> (lo, hi)."""
        return {f.name: f.metadata["tune"] for f in dataclasses.fields(cls)
                if isinstance(f.metadata.get("tune"), tuple)}

    @classmethod
    def joint_fields(cls) -> tuple[str, ...]:
        """Names of the per-joint gains (the fields that may differ across a batch)."""
        return tuple(cls._gain_rules())

    def for_joints(self, n: int) -> ControllerParams:
        """A copy with every per-joint gain an array of n entries (checked)."""
        changes = {}
        for name, (_, finite, _) in self._gain_rules().items():
            value = getattr(self, name)
            if value is None:
                continue
            where = f"{type(self).__name__}.{name}"
            if finite:
                changes[name] = as_joint_array(where, value, n)
            else:   # ±inf allowed (validated in __post_init__): only the shape to check
                arr = np.asarray(value, dtype=float)
                if arr.ndim and arr.shape[-1:] != (n,):
                    raise DimensionError(f"{where} must be a scalar or have {n} entries (one per joint), "
                                         f"got shape {arr.shape}")
                changes[name] = np.full(n, float(arr)) if arr.ndim == 0 else arr
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = np.asarray(v).tolist() if isinstance(v, (np.ndarray, list, tuple)) else v
        return out

    @classmethod
    def from_dict(cls, d: dict) -> ControllerParams:
        """Build from a plain dict (TOML ``[controller] gains``); unknown keys are refused.

        Init-only variables (``dataclasses.InitVar``, e.g. ``poles``) are accepted too.
        """
        names = {f.name for f in dataclasses.fields(cls)} | set(cls._init_only())
        unknown = sorted(set(d) - names)
        if unknown:
            raise UnknownNameError(f"unknown parameter(s) {unknown} for {cls.__name__}; valid: {sorted(names)}")
        return cls(**d)

    @classmethod
    def _init_only(cls) -> tuple[str, ...]:
        """Constructor arguments that are not fields (``dataclasses.InitVar``)."""
        fields = {f.name for f in dataclasses.fields(cls)}
        return tuple(k for k in inspect.signature(cls).parameters if k not in fields)

    @staticmethod
    def stack(items: list[ControllerParams]) -> ControllerParams:
        """One parameter set holding per-scenario gains, shape (B, n), for a batch.

        Non-gain fields (flags, times) must be equal across the batch; an optional gain
        must be given for every scenario of the batch or for none.
        """
        first = items[0]
        if all(p is first for p in items):   # one controller shared by the whole batch
            return first
        joint = first.joint_fields()
        for other in items[1:]:
            if type(other) is not type(first):
                raise ParameterError("a batch must use one controller type")
            for f in dataclasses.fields(first):
                if f.name not in joint and not _same(getattr(other, f.name), getattr(first, f.name)):
                    raise ParameterError(f"batched scenarios must share {f.name!r} "
                                         f"({getattr(first, f.name)!r} vs {getattr(other, f.name)!r})")
        changes = {}
        for name in joint:
            values = [getattr(p, name) for p in items]
            if any(v is None for v in values):
                if all(v is None for v in values):
                    continue
                raise ParameterError(f"batched scenarios must all give {name!r} or all leave it unset")
            arrays = [np.asarray(v, dtype=float) for v in values]
            if all(np.array_equal(a, arrays[0]) for a in arrays):
                continue
            changes[name] = np.stack(arrays)
        return dataclasses.replace(first, **changes) if changes else first


#: Functions ``namer(controller) -> str | None`` that name a controller in its
#: description, first answer wins (:mod:`dsmc_pin.controllers.registry` adds its presets'
#: rule when it loads; this module knows no registry).
NAMERS: list = []


class Controller(ABC):
    """Base class.  Subclasses set ``name`` and ``Params`` and implement the two methods.

    ``initial_state(q0, v0, period)`` returns the state before the first control period,
    including every per-run constant (gains as (B, n) arrays, factors depending on the
    period T, anything taken from q0); ``step(state, t, q, v, ref)`` returns a
    :class:`StepOutput`.  Every array is (B, n).  The controller object itself never
    changes after construction.
    """

    name: ClassVar[str] = "controller"
    Params: ClassVar[type[ControllerParams]] = ControllerParams
    #: Diagnostics this controller reports as estimates (k̂, û_d) rather than sliding variables.
    estimate_keys: ClassVar[tuple[str, ...]] = ()
    #: Whether :meth:`accommodate` reconfigures it on a diagnosis.
    accommodates: ClassVar[bool] = False

    def __init__(self, arm, params: ControllerParams | None = None, **overrides):
        if params is None:
            params = self.Params(**overrides)
        elif overrides:
            params = dataclasses.replace(params, **overrides)
        if not isinstance(params, self.Params):
            raise ParameterError(f"{type(self).__name__} needs {self.Params.__name__}, got {type(params).__name__}")
        self.arm = arm
        self.n = arm.n
        self.params = params.for_joints(arm.n) if _is_unstacked(params) else params

    @abstractmethod
    def initial_state(self, q0: np.ndarray, v0: np.ndarray, period: float) -> Any:
        """The state before the first control period; q0, v0 of shape (B, n) (measured), period in s."""

    @abstractmethod
    def step(self, state, t: float, q: np.ndarray, v: np.ndarray, ref: tuple) -> StepOutput:
        """One control period at time t (s): measured q, q̇ (B, n) and reference (q_d, q̇_d, q̈_d)."""

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """The controller model's G(q) for q of shape (B, n), N·m (see :func:`gravity_batch`)."""
        return gravity_batch(self.arm, q)

    def informed(self, hardware) -> Controller:
        """This controller told what the hardware's datasheets say (a
        :class:`~dsmc_pin.sensors.Hardware`: sensor noise and resolution, latency, torque
        limits), before a run; never the faults or the disturbance.  The default ignores
        it; a controller that uses it returns a copy with its parameters filled in."""
        return self

    def residual_filter(self) -> tuple[float, int] | None:
        """(observer gain K_O in 1/s, latency in periods) of the generalized-momentum
        residual this controller reports as the diagnostic ``residual``, for the
        diagnosis stage to pair with; None when it reports none (no diagnosis then)."""
        return None

    def accommodate(self, state, codes: np.ndarray):
        """The state reconfigured on a diagnosis (codes (B, n), :data:`dsmc_pin.diagnosis.CODES`:
        the classes confirmed for acting on, ``Diagnoser.actionable``); the default keeps
        it (see :attr:`accommodates`).  An override that takes a keyword ``probe`` is
        given the diagnosis's bounded probe (B, n), N·m, to command to the joints it made
        passive or locked, so that the diagnosis can see whether they deliver again."""
        return state

    def _constants(self, T: float, B: int, build):
        """Deprecated: compute per-run constants in :meth:`initial_state` and carry them in the state.

        Kept, working, until ``dsmc.py`` stops calling it: ``build(params, T, B, n)``
        computed once per (params, T, B) and memoised on the controller.
        """
        memo: tuple[Any, dict[Any, Any]] | None = self.__dict__.get("_memo")
        if memo is None or memo[0] is not self.params:
            warnings.warn(f"{type(self).__name__}: Controller._constants is deprecated; compute the constants "
                          "in initial_state and carry them in the state", DeprecationWarning, stacklevel=2)
            memo = self.__dict__["_memo"] = (self.params, {})
        key = (T, B)
        c = memo[1].get(key)
        if c is None:
            c = memo[1][key] = build(self.params, T, B, self.n)
        return c

    def describe(self) -> dict:
        """``{"name", "params", "estimate_keys"}`` (what results record); the name is that of
        the registered preset whose defaults these parameters match (e.g. ``smc-sat``; the
        registry adds that rule to :data:`NAMERS`), else the class's ``name``."""
        name = next((found for namer in NAMERS if (found := namer(self))), type(self).name)
        return {"name": name, "params": self.params.to_dict(), "estimate_keys": list(self.estimate_keys)}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.arm.name!r}, {self.params})"


def _same(a, b) -> bool:
    # Non-gain fields may be arrays: ``!=`` would be ambiguous.
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def _is_unstacked(params: ControllerParams) -> bool:
    return all(np.ndim(getattr(params, f)) <= 1 for f in params.joint_fields())


# ============================================================================ compiled controllers
class Bound(NamedTuple):
    """A compiled controller bound to a run (:meth:`CompiledController.bind`): its
    per-run constants ``P`` (a NamedTuple of arrays and numbers), its evolving state ``S``
    (a NamedTuple of arrays, rows written in place by its kernel, one row per scenario)
    and its diagnostics ``D`` (nd, B, n), one row per name of ``diagnostics``."""

    P: Any
    S: Any
    D: np.ndarray


class CompiledState(NamedTuple):
    """What :meth:`CompiledController.initial_state` returns: the bound arrays, the
    controller arm's dynamics for the kernel (:func:`~dsmc_pin.dynamics.arm_kernel`) and
    the diagnosis codes it accommodates (:meth:`CompiledController.accommodate`)."""

    bound: Bound
    dyn: Any
    codes: np.ndarray


class CompiledController(Controller):
    """A controller whose whole period is one compiled row kernel, so that it runs
    inside the compiled closed loop (:mod:`dsmc_pin.loop`).

    A subclass sets ``name``, ``Params``, ``diagnostics`` (the names of its diagnostics'
    rows) and ``kernel``, a :func:`~dsmc_pin.jit.kernel` with the signature::

        kernel(b, c, t, P, S, D, bus, codes, dyn)

    for scenario b of the batch (worker c, time t in s): it reads the measurement and
    the reference from ``bus`` rows QM, VM, QD, VD, AD (:mod:`dsmc_pin.bus`), writes its
    command into row TAU and its diagnostics into D[:, b], and updates its state row b
    of S in place.  ``codes`` (B, n) int are the diagnosis's decisions it may
    accommodate (zeros without a diagnosis); ``dyn`` is its arm's dynamics for
    :mod:`dsmc_pin.dynamics` (``rnea(dyn, c, q, v, a, out)``, ...).

    :meth:`bind` builds (P, S, D) from the first measurement.  :meth:`initial_state` and
    :meth:`step` run the same kernel from Python on (B, n) arrays (a functional step:
    the state handed in is not modified).
    """

    diagnostics: ClassVar[tuple[str, ...]] = ()
    kernel: ClassVar[Any] = None

    @abstractmethod
    def bind(self, q0: np.ndarray, v0: np.ndarray, period: float) -> Bound:
        """Constants, initial state and diagnostics of a run, from the first measurement
        q0, v0 (B, n) and the control period (s)."""

    def initial_state(self, q0, v0, period):
        q0, v0 = np.asarray(q0, dtype=float), np.asarray(v0, dtype=float)
        return CompiledState(self.bind(q0, v0, period), arm_kernel(self.arm, 1),
                             np.zeros(q0.shape, dtype=np.int64))

    def accommodate(self, state: CompiledState, codes: np.ndarray) -> CompiledState:
        """The state with the diagnosis codes (B, n) the kernel reconfigures on (a
        controller with ``accommodates``; inside the loop the diagnosis hands them over)."""
        return state._replace(codes=np.ascontiguousarray(codes, dtype=np.int64))

    def step(self, state: CompiledState, t, q, v, ref):
        B, n = q.shape
        bound = state.bound
        new = Bound(bound.P, _copy_state(bound.S), bound.D.copy())
        bus = np.zeros((S.NSIG, B, n))
        bus[S.QM], bus[S.VM] = q, v
        bus[S.QD], bus[S.VD], bus[S.AD] = (np.broadcast_to(x, (B, n)) for x in ref)
        controller_rows(type(self))(float(t), new.P, new.S, new.D, bus, state.codes, state.dyn)
        return StepOutput(bus[S.TAU].copy(), CompiledState(new, state.dyn, state.codes),
                          SlotDiagnostics(new.D, {k: i for i, k in enumerate(self.diagnostics)}))


def _copy_state(St):
    """A copy of a state NamedTuple (arrays copied, the rest kept)."""
    if not isinstance(St, tuple) or not hasattr(St, "_fields"):
        return St
    return type(St)(*(x.copy() if isinstance(x, np.ndarray) else x for x in St))


#: The controller kernel :func:`_controller_rows` names (bound per class by jit.bind).
CONTROL: Any = None


def _controller_rows(t, P, St, D, bus, codes, dyn):
    """A compiled controller's kernel ``CONTROL`` on every row of the bus."""
    for b in range(bus.shape[1]):
        CONTROL(b, 0, t, P, St, D, bus, codes, dyn)


_ROWS: dict[type, Any] = {}


def controller_rows(controller_cls: type[CompiledController]):
    """The compiled controller class's kernel over every row (what its Python ``step``
    runs, and the loop's Python-driven periods), bound once per class."""
    if controller_cls not in _ROWS:
        tag = hashlib.sha1(f"{controller_cls.__module__}.{controller_cls.__qualname__}".encode()).hexdigest()[:12]
        label = re.sub(r"[^A-Za-z0-9_]", "_", controller_cls.__name__)[:24]
        _ROWS[controller_cls] = bind(_controller_rows, f"rows_{label}_{tag}", CONTROL=controller_cls.kernel)
    return _ROWS[controller_cls]
