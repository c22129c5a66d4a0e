"""Build of the C kernels (cubeseg._ckernels); everything else is in pyproject.toml.

The extension is optional: without a working C compiler the install still succeeds and
cubeseg uses its numba kernels instead (see cubeseg/_kernels.py and docs/projection.md).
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
    ext_modules=[Extension("cubeseg._ckernels", ["cubeseg/_ckernels.c"], optional=True)],
    cmdclass={"build_ext": BuildExt},
)
