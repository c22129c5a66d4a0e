"""Build of the C kernels (cubeseg.kernels._points); everything else is in pyproject.toml.

The extension is required: ``pip install`` needs a C compiler and Python's headers (on
Debian/Ubuntu ``gcc`` and ``python3-dev``; in conda the ``c-compiler`` package). See
cubeseg/kernels/__init__.py and docs/projection.md.
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class BuildExt(build_ext):
    """Compiler flags per compiler: no FMA contraction, so results match numpy bit for bit."""

    def build_extensions(self) -> None:
        if self.compiler.compiler_type == "msvc":
            args = ["/O2", "/fp:precise"]
        else:
            args = ["-O3", "-ffp-contract=off", "-fno-math-errno", "-std=c11"]
        for ext in self.extensions:
            ext.extra_compile_args = args
        super().build_extensions()


setup(
    ext_modules=[Extension("cubeseg.kernels._points", ["cubeseg/kernels/_points.c"])],
    cmdclass={"build_ext": BuildExt},
)
