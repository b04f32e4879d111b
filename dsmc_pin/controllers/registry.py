"""Controllers by name: registration, presets and the ``dsmc_pin.controllers`` entry points.

A name usable from TOML (``[controller] name = ...``), the CLI (``--controller``) and
campaigns is one of:

* a :class:`~dsmc_pin.controllers.base.Controller` subclass registered by the
  :func:`register_controller` decorator under its ``name``;
* a :class:`Preset`: a named parameter set of a registered class
  (``register_preset("smc-sat", ClassicalSMC, switching="sat")``), not a subclass;
* an entry point of the group ``dsmc_pin.controllers`` declared by an installed
  package, e.g. in its ``pyproject.toml``::

      [project.entry-points."dsmc_pin.controllers"]
      my-pd = "my_package.control:MyPD"        # a Controller subclass, a Preset or a module

  Entry points are read lazily: a lookup of an unknown name loads only the entry
  points of that name; iterating :data:`CONTROLLERS` loads them all.  An entry point
  that fails to load is reported (warning) and its name stays unknown, with the
  reason in the error, so one broken plug-in cannot break the others;
* a class registered by a module (or a ``.py`` file) named in the environment variable
  ``DSMC_PIN_CONTROLLER_MODULES`` (``os.pathsep``-separated), imported at the first
  lookup: a loose file works from the CLI and in campaign worker processes without
  packaging it, e.g. ``DSMC_PIN_CONTROLLER_MODULES=examples/my_controller.py
  dsmc-pin simulate paper-fault-free --controller pd-gravity --out out/pd``.

:data:`CONTROLLERS` is a read-only mapping name -> class or preset; both have
``.Params``, and :func:`make_controller` builds either.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import os
import re
import sys
import types
import warnings
from collections.abc import Iterator, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ..errors import DsmcError, ParameterError, UnknownNameError
from .base import NAMERS, Controller, ControllerParams

__all__ = [
    "CONTROLLERS",
    "ENTRY_POINT_GROUP",
    "MODULES_ENV",
    "ControllerRegistry",
    "Preset",
    "describe_name",
    "make_controller",
    "register_controller",
    "register_preset",
]

#: The entry-point group read by :data:`CONTROLLERS`.
ENTRY_POINT_GROUP = "dsmc_pin.controllers"
#: Environment variable naming modules (or .py files) to import for their controllers.
MODULES_ENV = "DSMC_PIN_CONTROLLER_MODULES"

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")

C = TypeVar("C", bound=type)


@dataclasses.dataclass(frozen=True, eq=False)
class Preset:
    """A named parameter set of a controller class: ``base`` with other ``defaults``.

    Calling it builds the controller: ``Preset(arm, params=None, **overrides)``, where
    overrides win over the preset's defaults, which win over the class's.  The built
    object is a plain ``base`` instance; its ``describe()`` reports this preset's name
    while its parameters still match the preset's defaults.
    """

    name: str
    base: type[Controller]
    defaults: Mapping[str, Any]
    doc: str = ""

    def __post_init__(self):
        object.__setattr__(self, "defaults", types.MappingProxyType(dict(self.defaults)))

    def __reduce__(self):
        # a mapping proxy does not pickle: rebuild from a plain dict (process pools)
        return (Preset, (self.name, self.base, dict(self.defaults), self.doc))

    @property
    def Params(self) -> type[ControllerParams]:   # the same attribute as Controller.Params
        return self.base.Params

    @property
    def estimate_keys(self) -> tuple[str, ...]:
        return self.base.estimate_keys

    def params(self, **overrides) -> ControllerParams:
        """The preset's parameter set, with ``overrides`` (unknown names refused)."""
        return self.base.Params.from_dict({**self.defaults, **overrides})

    def __call__(self, arm, params: ControllerParams | None = None, **overrides) -> Controller:
        if params is None:
            return self.base(arm, self.params(**overrides))
        return self.base(arm, params, **overrides)

    def matches(self, params: ControllerParams) -> bool:
        """Whether every default of the preset holds in ``params`` (per joint, per scenario)."""
        for key, want in self.defaults.items():
            have = getattr(params, key)
            if isinstance(want, str) or isinstance(have, str) or want is None or have is None:
                if have != want:
                    return False
            elif not np.all(np.asarray(have) == np.asarray(want)):
                return False
        return True

    def __repr__(self) -> str:
        shown = ", ".join(f"{k}={v!r}" for k, v in self.defaults.items())
        return f"Preset({self.name!r}, {self.base.__name__}, {shown})"


Factory = type[Controller] | Preset


class ControllerRegistry(Mapping[str, Factory]):
    """Name -> controller class or :class:`Preset`, with entry points read on demand."""

    def __init__(self, group: str = ENTRY_POINT_GROUP):
        self._group = group
        self._items: dict[str, Factory] = {}
        self._scanned = False
        self._tried: set[str] = set()
        self._failed: dict[str, str] = {}
        self._from_entry_point: set[str] = set()    # names this registry loaded from an entry point
        self._modules_done = False
        self._module_errors: list[str] = []

    # ------------------------------------------------------------ registration
    def register(self, obj: Factory, name: str | None = None, *, replace: bool = False) -> Factory:
        """Register a Controller subclass or a Preset under ``name`` (default: its ``name``).

        Registering the same object again is a no-op; another object under a taken name
        is refused unless ``replace``.
        """
        if isinstance(obj, Preset):
            own = obj.name
        elif isinstance(obj, type) and issubclass(obj, Controller):
            own = obj.name
            if "name" not in vars(obj):
                raise ParameterError(f"{obj.__name__} must set its own class attribute `name` to be registered")
        else:
            raise ParameterError(f"only Controller subclasses and presets can be registered, got {obj!r}")
        name = own if name is None else name
        if not isinstance(name, str) or not _NAME.match(name):
            raise ParameterError(f"controller name {name!r} must be letters, digits, '-', '_', '.' or '+' "
                                 "(starting with a letter or digit)")
        if name != own:
            raise ParameterError(f"{obj!r} is named {own!r}, not {name!r}: its describe() would disagree "
                                 "with the name it is registered under")
        old = self._items.get(name)
        if isinstance(old, Preset) and isinstance(obj, Preset) and old.base is obj.base \
                and _same_defaults(old.defaults, obj.defaults):
            return old          # the same parameter set, registered twice (keep the first)
        if old is not None and old is not obj and not replace:
            raise ParameterError(f"controller name {name!r} is already registered ({_label(old)}); "
                                 f"choose another name or pass replace=True")
        self._items[name] = obj
        self._failed.pop(name, None)
        return obj

    def unregister(self, name: str) -> None:
        """Forget ``name`` (tests, interactive sessions); unknown names are ignored."""
        self._items.pop(name, None)
        self._tried.discard(name)
        self._from_entry_point.discard(name)

    def rescan(self) -> None:
        """Read the entry points again on the next lookup (after installing a plug-in)."""
        self._scanned = False
        self._tried.clear()
        self._failed.clear()
        self._modules_done = False
        self._module_errors.clear()

    # ------------------------------------------------------------ entry points
    def _entry_points(self, name: str | None = None):
        eps = metadata.entry_points(group=self._group)
        return [ep for ep in eps if name is None or ep.name == name]

    def _load(self, ep) -> None:
        if ep.name in self._from_entry_point:
            return
        if ep.name in self._items:
            dist = getattr(getattr(ep, "dist", None), "name", None)
            if dist not in (None, "dsmc-pin", "dsmc_pin"):
                warnings.warn(f"entry point {ep.name!r} = {ep.value!r} of {dist} is shadowed by the "
                              f"registered controller {_label(self._items[ep.name])}", RuntimeWarning, stacklevel=4)
            return
        try:
            obj = ep.load()
            if isinstance(obj, types.ModuleType):     # importing the module ran its decorators
                if ep.name not in self._items:
                    raise ParameterError(f"module {obj.__name__} registers no controller named {ep.name!r}")
            else:
                self.register(obj, ep.name)
            self._from_entry_point.add(ep.name)
        except Exception as exc:  # noqa: BLE001 - a broken plug-in must not break the others
            reason = f"{type(exc).__name__}: {exc}"
            self._failed[ep.name] = f"entry point {ep.name!r} = {ep.value!r} failed to load ({reason})"
            warnings.warn(self._failed[ep.name], RuntimeWarning, stacklevel=4)

    def _import_modules(self) -> None:
        """Import the modules named in ``$DSMC_PIN_CONTROLLER_MODULES`` (once): module
        names or ``.py`` files, separated by ``os.pathsep``; their decorators register."""
        if self._modules_done:
            return
        self._modules_done = True
        for item in filter(None, (x.strip() for x in os.environ.get(MODULES_ENV, "").split(os.pathsep))):
            try:
                if item.endswith(".py"):
                    path = Path(item).expanduser().resolve()
                    mod_name = f"dsmc_pin_user_{path.stem}"
                    if mod_name not in sys.modules:
                        spec = importlib.util.spec_from_file_location(mod_name, path)
                        if spec is None or spec.loader is None or not path.is_file():
                            raise FileNotFoundError(f"no such file: {str(path)!r}")
                        module = importlib.util.module_from_spec(spec)
                        sys.modules[mod_name] = module
                        try:
                            spec.loader.exec_module(module)
                        except BaseException:
                            del sys.modules[mod_name]
                            raise
                else:
                    importlib.import_module(item)
            except Exception as exc:  # noqa: BLE001 - reported, the other modules still load
                msg = f"{MODULES_ENV} entry {item!r} failed to import ({type(exc).__name__}: {exc})"
                self._module_errors.append(msg)
                warnings.warn(msg, RuntimeWarning, stacklevel=4)

    def _scan(self, name: str | None = None) -> None:
        self._import_modules()
        if name is not None and name in self._items:
            return
        if self._scanned or (name is not None and name in self._tried):
            return
        for ep in self._entry_points(name):
            if ep.name not in self._failed:        # reported once, until rescan()
                self._load(ep)
        if name is None:
            self._scanned = True
        else:
            self._tried.add(name)

    # ------------------------------------------------------------ mapping
    def __getitem__(self, name: str) -> Factory:
        if not isinstance(name, str):
            raise UnknownNameError(f"a controller name must be a string, got {type(name).__name__} {name!r}; "
                                   f"valid controllers: {sorted(self)}")
        if name in self._items:
            return self._items[name]
        self._scan(name)
        if name in self._items:
            return self._items[name]
        if name in self._failed:
            raise UnknownNameError(f"controller {name!r} is unavailable: {self._failed[name]}")
        extra = "".join(f"; {m}" for m in self._module_errors)
        raise UnknownNameError(f"unknown controller {name!r}; valid controllers: {sorted(self)}{extra}")

    def __contains__(self, name: object) -> bool:
        if not isinstance(name, str):
            return False
        if name in self._items:
            return True
        self._scan(name)
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        self._scan()
        return iter(list(self._items))

    def __len__(self) -> int:
        self._scan()
        return len(self._items)

    def __repr__(self) -> str:
        return f"ControllerRegistry({sorted(self._items)})"


def _same_defaults(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    if set(a) != set(b):
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, str) or isinstance(y, str) or x is None or y is None:
            if x != y:
                return False
        elif (type(x) is not type(y) and (isinstance(x, bool) or isinstance(y, bool))
              or np.shape(x) != np.shape(y) or not np.all(np.asarray(x) == np.asarray(y))):
            return False
    return True


def _label(obj: Factory) -> str:
    if isinstance(obj, Preset):
        return repr(obj)
    return f"{obj.__module__}.{obj.__qualname__}"


#: Every controller by name (classes and presets); ``"dsmc"`` is the default.
CONTROLLERS = ControllerRegistry()


def register_controller(cls: C | None = None, *, replace: bool = False) -> Any:
    """Class decorator: make a Controller subclass usable by its ``name`` everywhere.

    ::

        @register_controller
        class MyPD(Controller):
            name = "my-pd"
            ...

    ``replace=True`` (``@register_controller(replace=True)``) re-binds a taken name.
    """
    def deco(c: C) -> C:
        CONTROLLERS.register(c, replace=replace)
        return c

    return deco if cls is None else deco(cls)


def register_preset(name: str, base_class: type[Controller], *, doc: str = "", replace: bool = False,
                    **defaults) -> Preset:
    """Register ``name`` as ``base_class`` with other parameter defaults, and return the preset.

    The defaults are checked now (unknown names, out-of-range values), so a bad preset
    fails at import rather than at the first run.  Example::

        SaturatedSMC = register_preset("smc-sat", ClassicalSMC, switching="sat")
        make_controller("smc-sat", arm, k=30.0)     # ClassicalSMC, switching "sat", k 30
    """
    if not (isinstance(base_class, type) and issubclass(base_class, Controller)):
        raise ParameterError(f"register_preset({name!r}): base_class must be a Controller subclass, "
                             f"got {base_class!r}")
    try:
        base_class.Params.from_dict(dict(defaults))
    except DsmcError as exc:
        raise type(exc)(f"preset {name!r}: {exc}") from None
    preset = Preset(name, base_class, dict(defaults), doc)
    return CONTROLLERS.register(preset, replace=replace)  # type: ignore[return-value]


def make_controller(name: str, arm, **gains) -> Controller:
    """Build the controller (or preset) ``name`` for ``arm``, with ``gains`` overriding its defaults."""
    factory = CONTROLLERS[name]
    if isinstance(factory, Preset):
        return factory(arm, factory.params(**gains))
    return factory(arm, factory.Params.from_dict(gains) if gains else None)


def describe_name(ctrl: Controller) -> str:
    """The name ``ctrl.describe()`` reports: the registered preset of its class whose
    defaults its parameters match (the one with most defaults, then the first
    registered), else the class's own ``name``.  A function of the class and the
    parameters only, so a controller rebuilt from stacked parameters keeps its name."""
    best: Preset | None = None
    for obj in list(CONTROLLERS._items.values()):
        if isinstance(obj, Preset) and obj.base is type(ctrl) and obj.matches(ctrl.params) \
                and (best is None or len(obj.defaults) > len(best.defaults)):
            best = obj
    return best.name if best is not None else type(ctrl).name


NAMERS.append(describe_name)
