"""Controllers by name: gains declared once, the decorator, presets, entry points, and the
documented example controller run by name through a scenario."""

import dataclasses
import importlib.util
import sys
import textwrap
import warnings
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from dsmc_pin.controllers import (
    CONTROLLERS,
    ENTRY_POINT_GROUP,
    ClassicalSMC,
    Controller,
    ControllerParams,
    Preset,
    SaturatedSMC,
    StepOutput,
    gain,
    gravity_batch,
    make_controller,
    register_controller,
    register_preset,
)
from dsmc_pin.errors import (
    DimensionError,
    ParameterError,
    ScenarioError,
    UnknownNameError,
)
from dsmc_pin.scenarios import Scenario

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ gains declared once
@dataclass(frozen=True)
class _Gains(ControllerParams):
    a: float = gain(1.0, ">0")
    b: float = gain(0.0, ">=0")
    c: float = gain(-1.0, "<0")
    k: float = gain(0.5, "(0, 1]")
    w: float = gain(np.inf, ">0", finite=False)
    m: object = gain(None, ">0", optional=True)
    mode: str = "x"


def test_a_gain_is_validated_from_its_declaration_alone():
    p = _Gains()
    assert _Gains.joint_fields() == ("a", "b", "c", "k", "w", "m")
    for kwargs, msg in [({"a": 0.0}, "a must be > 0"), ({"b": -1e-9}, "b must be >= 0"), ({"c": 0.0}, "c must be < 0"),
                        ({"k": 1.5}, r"k must be in \(0, 1\]"), ({"k": 0.0}, r"k must be in \(0, 1\]"),
                        ({"a": np.inf}, "a must be finite"), ({"w": np.nan}, "w must be finite"),
                        ({"w": -np.inf}, "w must be > 0"), ({"a": True}, "a must be a number"),
                        ({"a": "x"}, "a must be a number"), ({"m": -2.0}, "m must be > 0"),
                        ({"a": [1.0, -1.0]}, "a must be > 0")]:
        with pytest.raises(ParameterError, match=msg):
            _Gains(**kwargs)
    assert _Gains(k=1.0).k == 1.0 and _Gains(w=np.inf).w == np.inf and p.m is None
    with pytest.raises(ParameterError, match="gain rule '>>0' is not understood"):
        gain(1.0, ">>0")


def test_declared_gains_broadcast_and_stack_for_batches():
    p = _Gains(a=[1.0, 2.0]).for_joints(2)
    np.testing.assert_array_equal(p.a, [1.0, 2.0])
    np.testing.assert_array_equal(p.w, [np.inf, np.inf])
    assert p.m is None
    with pytest.raises(DimensionError, match="2 entries"):
        _Gains(a=[1.0, 2.0, 3.0]).for_joints(2)
    with pytest.raises(DimensionError, match="2 entries"):
        _Gains(w=[1.0, 2.0, 3.0]).for_joints(2)
    s = ControllerParams.stack([_Gains(a=1.0).for_joints(2), _Gains(a=3.0).for_joints(2)])
    np.testing.assert_array_equal(s.a, [[1.0, 1.0], [3.0, 3.0]])
    with pytest.raises(ParameterError, match="must share 'mode'"):
        ControllerParams.stack([_Gains(mode="x"), _Gains(mode="y")])
    with pytest.raises(ParameterError, match="all give 'm' or all leave it unset"):
        ControllerParams.stack([_Gains(m=1.0), _Gains()])


def test_the_legacy_tuples_still_work():
    @dataclass(frozen=True)
    class Legacy(ControllerParams):
        x: float = 1.0
        y: float = 0.0
        z: float = -1.0
        _positive = ("x",)
        _nonnegative = ("y",)
        _negative = ("z",)

    assert Legacy.joint_fields() == ("x", "y", "z")
    for kwargs, msg in [({"x": 0.0}, "x must be > 0"), ({"y": -1.0}, "y must be >= 0"), ({"z": 1.0}, "z must be < 0")]:
        with pytest.raises(ParameterError, match=msg):
            Legacy(**kwargs)


# ------------------------------------------------------------------ decorator and registry
class _Zero(Controller):
    name = "test-zero"

    def initial_state(self, q0, v0, period):
        return ()

    def step(self, state, t, q, v, ref):
        return StepOutput(np.zeros_like(q), state, {})


@pytest.fixture
def registry_cleanup():
    names = []
    yield names
    for n in names:
        CONTROLLERS.unregister(n)


def test_register_controller_makes_the_name_usable(paper_arm, registry_cleanup):
    registry_cleanup.append("test-zero")
    assert "test-zero" not in CONTROLLERS
    assert register_controller(_Zero) is _Zero
    assert register_controller(_Zero) is _Zero                  # again: a no-op
    assert CONTROLLERS["test-zero"] is _Zero and "test-zero" in sorted(CONTROLLERS)
    assert isinstance(make_controller("test-zero", paper_arm), _Zero)

    class Other(_Zero):
        name = "test-zero"

    with pytest.raises(ParameterError, match="'test-zero' is already registered"):
        register_controller(Other)
    register_controller(replace=True)(Other)
    assert CONTROLLERS["test-zero"] is Other


def test_bad_registrations_are_refused():
    class Unnamed(_Zero):
        pass

    with pytest.raises(ParameterError, match="must set its own class attribute `name`"):
        register_controller(Unnamed)

    class BadName(_Zero):
        name = "has space"

    with pytest.raises(ParameterError, match="must be letters, digits"):
        register_controller(BadName)
    with pytest.raises(ParameterError, match="only Controller subclasses and presets"):
        CONTROLLERS.register(object)
    with pytest.raises(UnknownNameError, match="valid controllers"):
        CONTROLLERS["no-such-controller"]


def test_gravity_batch_is_the_gravity_torque_of_each_row(paper_arm):
    q = np.array([[0.3, -0.2], [1.0, 2.0], [0.0, 0.0]])
    np.testing.assert_allclose(gravity_batch(paper_arm, q), [paper_arm.gravity_torque(x) for x in q], atol=1e-12)


def test_constants_is_deprecated_but_works(paper_arm):
    ctrl = _Zero(paper_arm)
    calls = []

    def build(p, T, B, n):
        calls.append((T, B, n))
        return np.full((B, n), T)

    with pytest.warns(DeprecationWarning, match="_constants is deprecated"):
        c = ctrl._constants(0.01, 3, build)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ctrl._constants(0.01, 3, build) is c             # memoised, no second warning
    assert calls == [(0.01, 3, 2)]


# ------------------------------------------------------------------ presets
def test_smc_sat_is_a_preset_of_classical_smc(paper_arm):
    assert isinstance(CONTROLLERS["smc-sat"], Preset) and CONTROLLERS["smc-sat"] is SaturatedSMC
    ctrl = make_controller("smc-sat", paper_arm, k=30.0)
    assert type(ctrl) is ClassicalSMC and ctrl.params.switching == "sat"
    np.testing.assert_array_equal(ctrl.params.k, [30.0, 30.0])
    assert ctrl.describe()["name"] == "smc-sat"
    assert SaturatedSMC(paper_arm).describe()["name"] == "smc-sat"
    # the name follows the parameters: a preset overridden back to its base is the base
    assert make_controller("smc-sat", paper_arm, switching="sign").describe()["name"] == "smc-sign"
    assert make_controller("smc-sign", paper_arm, switching="sat").describe()["name"] == "smc-sat"
    assert make_controller("dsmc-noadapt", paper_arm).describe()["name"] == "dsmc-noadapt"
    assert make_controller("dsmc-noadapt", paper_arm).params.adapt is False
    with pytest.raises(UnknownNameError, match="valid"):
        make_controller("smc-sat", paper_arm, typo=1.0)


def test_register_preset_checks_its_defaults(registry_cleanup):
    with pytest.raises(UnknownNameError, match="preset 'smc-bad'.*unknown parameter"):
        register_preset("smc-bad", ClassicalSMC, kk=1.0)
    with pytest.raises(ParameterError, match="preset 'smc-bad'.*k must be > 0"):
        register_preset("smc-bad", ClassicalSMC, k=-1.0)
    with pytest.raises(ParameterError, match="base_class must be a Controller subclass"):
        register_preset("smc-bad", dict, k=1.0)
    assert "smc-bad" not in CONTROLLERS
    registry_cleanup.append("smc-soft")
    p = register_preset("smc-soft", ClassicalSMC, switching="sat", k=5.0)
    assert register_preset("smc-soft", ClassicalSMC, switching="sat", k=5.0) is p     # equal: a no-op
    with pytest.raises(ParameterError, match="already registered"):
        register_preset("smc-soft", ClassicalSMC, switching="sat", k=6.0)


def test_a_preset_keeps_its_name_through_a_scenario_and_a_batch(paper_arm):
    spec = {"duration": 0.2, "q0": [0.5, 0.0], "controller": {"name": "smc-sat", "gains": {"k": 25.0}}}
    r = Scenario(spec).run()
    assert r.meta["controller"]["name"] == "smc-sat"
    assert r.meta["controller"]["params"]["switching"] == "sat"


# ------------------------------------------------------------------ entry points
def _fake_distribution(root: Path, entries: dict[str, str], module_source: str, dist="fake-dsmc-plugin"):
    """A minimal installed distribution on ``root`` (METADATA, entry_points.txt, one module)."""
    info = root / f"{dist.replace('-', '_')}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    lines = "".join(f"{k} = {v}\n" for k, v in entries.items())
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\n{lines}")
    (root / "fake_dsmc_plugin.py").write_text(textwrap.dedent(module_source))


PLUGIN = """
    import numpy as np
    from dsmc_pin.controllers import Controller, StepOutput

    class Hold(Controller):
        name = "plugin-hold"

        def initial_state(self, q0, v0, period):
            return ()

        def step(self, state, t, q, v, ref):
            return StepOutput(self.gravity(q), state, {})

    class Misnamed(Hold):
        name = "something-else"
"""


def test_entry_points_are_read_lazily_and_a_broken_one_is_reported(paper_arm, tmp_path, monkeypatch,
                                                                   registry_cleanup):
    _fake_distribution(tmp_path, {"plugin-hold": "fake_dsmc_plugin:Hold",
                                  "plugin-broken": "fake_dsmc_plugin_missing:Nothing",
                                  "plugin-misnamed": "fake_dsmc_plugin:Misnamed"}, PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    registry_cleanup.extend(["plugin-hold", "plugin-broken", "plugin-misnamed"])
    monkeypatch.delitem(sys.modules, "fake_dsmc_plugin", raising=False)
    CONTROLLERS.rescan()
    try:
        assert {ep.name for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)} >= {"plugin-hold"}
        # a lookup loads only the entry point of that name
        assert "plugin-hold" in CONTROLLERS
        assert "fake_dsmc_plugin" in sys.modules and "fake_dsmc_plugin_missing" not in sys.modules
        ctrl = make_controller("plugin-hold", paper_arm)
        assert ctrl.describe()["name"] == "plugin-hold"
        with pytest.warns(RuntimeWarning, match="'plugin-broken'.*failed to load"):
            assert "plugin-broken" not in CONTROLLERS
        with pytest.raises(UnknownNameError, match="'plugin-broken' is unavailable.*ModuleNotFoundError"):
            CONTROLLERS["plugin-broken"]
        with pytest.warns(RuntimeWarning, match="'plugin-misnamed'.*named 'something-else'"):
            names = list(CONTROLLERS)                            # iteration reads every entry point
        assert "plugin-hold" in names and "dsmc" in names and "plugin-misnamed" not in names
    finally:
        CONTROLLERS.rescan()


def test_the_pyproject_entry_point_table_names_every_builtin_controller():
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    pyproject = ROOT / "pyproject.toml"
    if not pyproject.is_file():
        pytest.skip("not a source checkout")
    table = tomllib.loads(pyproject.read_text())["project"]["entry-points"][ENTRY_POINT_GROUP]
    builtin = {name for name, obj in CONTROLLERS._items.items()
               if (obj.base if isinstance(obj, Preset) else obj).__module__.startswith("dsmc_pin.")}
    assert set(table) == builtin
    for name, value in table.items():
        assert metadata.EntryPoint(name, value, ENTRY_POINT_GROUP).load() is CONTROLLERS[name], name


# ------------------------------------------------------------------ the example controller
@pytest.fixture
def example_controller(registry_cleanup):
    registry_cleanup.append("pd-gravity")
    path = ROOT / "examples" / "my_controller.py"
    spec = importlib.util.spec_from_file_location("my_controller_example", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_example_controller_runs_by_name_from_a_scenario(example_controller, paper_arm):
    """PD + exact gravity compensation regulates to any constant set-point (Lyapunov:
    V = ½ q̇ᵀMq̇ + ½ eᵀK_p e, V̇ = −q̇ᵀK_d q̇): from rest at 0 the error decays to 0."""
    assert CONTROLLERS["pd-gravity"] is example_controller.PDGravity
    spec = {"duration": 3.0, "q0": [0.0, 0.0], "reference": {"type": "constant", "q": [0.5, -0.3]},
            "controller": {"name": "pd-gravity", "gains": {"kp": 400.0, "kd": 60.0}}}
    r = Scenario(spec).run()
    assert not r.diverged
    assert r.meta["controller"]["name"] == "pd-gravity"
    e = np.abs(r.error)
    assert e[0].max() == pytest.approx(0.5)
    assert e[r.t >= 2.5].max() < 1e-3 * e[0].max()
    with pytest.raises((ScenarioError, ParameterError), match="kp must be > 0"):
        Scenario({**spec, "controller": {"name": "pd-gravity", "gains": {"kp": -1.0}}}).run()


def test_the_example_is_about_fifteen_lines():
    src = (ROOT / "examples" / "my_controller.py").read_text()
    body = src.split('"""', 2)[2]
    code = [ln for ln in body.splitlines() if ln.strip()]
    assert len(code) <= 18, len(code)


def test_dataclass_replace_keeps_declared_gains_valid():
    with pytest.raises(ParameterError, match="a must be > 0"):
        dataclasses.replace(_Gains(), a=-1.0)


def test_a_loose_file_named_in_the_environment_registers_its_controller(paper_arm, monkeypatch, tmp_path,
                                                                        registry_cleanup):
    """$DSMC_PIN_CONTROLLER_MODULES: what the CLI and campaign workers use for a file that
    is not an installed package.  A file that fails to import is named in the error."""
    from dsmc_pin.controllers.registry import MODULES_ENV

    registry_cleanup.append("pd-gravity")
    bad = tmp_path / "broken_controller.py"
    bad.write_text("raise RuntimeError('boom')\n")
    example = ROOT / "examples" / "my_controller.py"
    monkeypatch.setenv(MODULES_ENV, f"{bad}{__import__('os').pathsep}{example}")
    monkeypatch.delitem(sys.modules, "dsmc_pin_user_my_controller", raising=False)
    CONTROLLERS.rescan()
    try:
        with pytest.warns(RuntimeWarning, match="broken_controller.py.*RuntimeError: boom"):
            assert "pd-gravity" in CONTROLLERS
        assert type(make_controller("pd-gravity", paper_arm)).__module__ == "dsmc_pin_user_my_controller"
        with pytest.raises(UnknownNameError, match="broken_controller.py' failed to import"):
            CONTROLLERS["still-unknown"]
    finally:
        sys.modules.pop("dsmc_pin_user_my_controller", None)
        monkeypatch.delenv(MODULES_ENV)
        CONTROLLERS.unregister("pd-gravity")
        CONTROLLERS.rescan()


def test_presets_and_controllers_pickle_for_process_pools(paper_arm):
    import pickle

    p = pickle.loads(pickle.dumps(SaturatedSMC))
    assert p.name == "smc-sat" and p.base is ClassicalSMC and dict(p.defaults) == {"switching": "sat"}
    for name in ("smc-sat", "ctc-pid", "tde", "adrc"):
        c = pickle.loads(pickle.dumps(make_controller(name, paper_arm)))
        assert c.describe() == make_controller(name, paper_arm).describe()
