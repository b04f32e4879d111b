"""Build of dsmc-pin's optional native bridge (dsmc_pin/native/bridge.cpp).

Everything else is in pyproject.toml.  The bridge is compiled against the Pinocchio and
Eigen headers of the build environment (the ``pin`` and ``cmeel-eigen`` wheels of
[build-system] requires) and links Pinocchio's own libpinocchio_default.  It is
optional: without a C++ compiler, or if anything about it fails, the package installs
without it and runs every model through Pinocchio's Python bindings instead (same
numbers, slower single runs; ``dsmc_pin.native.STATUS`` says which).
"""

from __future__ import annotations

import importlib.util
import platform
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


def _cmeel_prefix() -> Path | None:
    """The cmeel.prefix folder holding the ``pin`` and ``cmeel-eigen`` wheels' headers
    (site-packages/cmeel.prefix, in the build environment or the current one)."""
    candidates = [Path(p) / "cmeel.prefix" for p in sys.path if p]
    spec = importlib.util.find_spec("cmeel")
    if spec is not None and spec.origin is not None:
        candidates.append(Path(spec.origin).resolve().parent.parent / "cmeel.prefix")
    for c in candidates:
        if (c / "include" / "pinocchio").is_dir() and (c / "include" / "eigen3").is_dir():
            return c
    return None


class OptionalNativeBuild(build_ext):
    """build_ext that finds Pinocchio's and Eigen's headers, and skips the bridge, with
    a message, when they or a compiler are missing."""

    def build_extensions(self):
        prefix = _cmeel_prefix()
        if prefix is None:
            print("dsmc-pin: Pinocchio or Eigen headers not found; the native bridge is not built "
                  "(single runs use Pinocchio's Python bindings)", file=sys.stderr)
            self.extensions = []
            return
        for ext in self.extensions:
            ext.include_dirs += [str(prefix / "include"), str(prefix / "include" / "eigen3")]
            ext.library_dirs += [str(prefix / "lib")]
            ext.libraries += ["pinocchio_default", f"boost_python{sys.version_info.major}{sys.version_info.minor}"]
        super().build_extensions()


#: The bridge shares Pinocchio's Model and Data with the wheel's bindings, whose layout
#: (Eigen's alignment and packet sizes) follows the instruction set they were compiled
#: for: the manylinux baseline.  A user's CXXFLAGS=-march=native (AVX-512, 64-byte
#: alignment) would build a bridge that misreads them, so these flags come last and win.
_BASELINE_ISA = ["-march=x86-64", "-mtune=generic"] if platform.machine() in ("x86_64", "AMD64") else []

bridge = Extension(
    "dsmc_pin.native._bridge",
    sources=["dsmc_pin/native/bridge.cpp"],
    language="c++",
    # Pinocchio's own compile definitions (its CMake config's INTERFACE_COMPILE_DEFINITIONS):
    # the Boost.MPL limits its joint variant needs, and the explicit template instances
    # of libpinocchio_default (the code the Python bindings run).
    define_macros=[("BOOST_MPL_LIMIT_LIST_SIZE", "30"), ("BOOST_MPL_LIMIT_VECTOR_SIZE", "30"),
                   ("BOOST_MPL_CFG_NO_PREPROCESSED_HEADERS", None), ("BOOST_FUSION_INVOKE_MAX_ARITY", "12"),
                   ("PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION", None)],
    extra_compile_args=["-std=c++17", "-O2", "-g0", "-w", "-fvisibility=hidden", *_BASELINE_ISA],
    # The wheel's libraries, from site-packages/dsmc_pin/native/ (they are loaded by
    # `import pinocchio` before the bridge in any case).
    runtime_library_dirs=["$ORIGIN/../../cmeel.prefix/lib"],
    optional=True,
)

setup(ext_modules=[bridge], cmdclass={"build_ext": OptionalNativeBuild})
