"""The code's structure (issue 31): settings as one object, short functions, small modules,
and Parquet/Zarr read and written only by cubeseg/io.

Measured with :mod:`ast` over cubeseg/: a public function (its name and those of the
classes around it without a leading underscore, not nested in another function) has at most
``MAX_KWONLY`` keyword-only parameters (the CLI's argparse parser aside); a function has
at most ``MAX_FUNCTION_LINES`` lines from its ``def`` line to its end, leaving out its
docstring; a module has at most ``MAX_MODULE_LINES`` lines; and no module outside
cubeseg/io imports ``pyarrow.parquet`` or ``zarr``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "cubeseg"
MAX_KWONLY = 8
MAX_FUNCTION_LINES = 100
MAX_MODULE_LINES = 800
#: Modules allowed to import the storage libraries.
IO_PACKAGE = PACKAGE / "io"
STORAGE_MODULES = ("pyarrow.parquet", "zarr")

Function = ast.FunctionDef | ast.AsyncFunctionDef


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _name(path: Path) -> str:
    return ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)


def _functions(
    node: ast.AST, prefix: str = "", public: bool = True
) -> Iterator[tuple[str, Function, bool]]:
    """Every function below ``node``: its dotted name, node, and whether it is public."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, Function):
            pub = public and not child.name.startswith("_")
            yield prefix + child.name, child, pub
            yield from _functions(child, f"{prefix}{child.name}.", False)
        elif isinstance(child, ast.ClassDef):
            pub = public and not child.name.startswith("_")
            yield from _functions(child, f"{prefix}{child.name}.", pub)


def _code_lines(fn: Function) -> int:
    """Lines from the ``def`` to the end, less the docstring's."""
    lines = fn.end_lineno - fn.lineno + 1
    first = fn.body[0]
    if (
        isinstance(first, ast.Expr)
        and isinstance(first.value, ast.Constant)
        and isinstance(first.value.value, str)
    ):
        lines -= first.end_lineno - first.lineno + 1
    return lines


def _all_functions() -> Iterator[tuple[str, Function, bool]]:
    for path in _modules():
        tree = ast.parse(path.read_text(), filename=str(path))
        for name, fn, public in _functions(tree):
            yield f"{_name(path)}.{name}", fn, public


def test_public_functions_take_few_keyword_only_parameters():
    offenders = {
        name: len(fn.args.kwonlyargs)
        for name, fn, public in _all_functions()
        if public and len(fn.args.kwonlyargs) > MAX_KWONLY
    }
    assert not offenders, (
        f"public functions with more than {MAX_KWONLY} keyword-only parameters (pass a "
        f"frozen settings dataclass instead): {offenders}"
    )


def test_functions_are_short():
    offenders = {
        name: _code_lines(fn)
        for name, fn, _ in _all_functions()
        if _code_lines(fn) > MAX_FUNCTION_LINES
    }
    assert not offenders, (
        f"functions over {MAX_FUNCTION_LINES} lines of code (def to end, without the "
        f"docstring): {offenders}"
    )


def test_modules_are_small():
    offenders = {
        _name(p): n for p in _modules() if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert not offenders, f"modules over {MAX_MODULE_LINES} lines: {offenders}"


def _imports(tree: ast.AST) -> Iterator[str]:
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module
            yield from (f"{node.module}.{a.name}" for a in node.names)


def test_storage_formats_only_through_io():
    offenders = {}
    for path in _modules():
        if IO_PACKAGE in path.parents:
            continue
        found = sorted(
            {
                name
                for name in _imports(ast.parse(path.read_text()))
                if any(name == m or name.startswith(f"{m}.") for m in STORAGE_MODULES)
            }
        )
        if found:
            offenders[_name(path)] = found
    assert not offenders, (
        f"Parquet/Zarr outside cubeseg/io (add a reader to cubeseg/io): {offenders}"
    )
