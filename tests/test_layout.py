"""The package's layering: the library never imports the command line, matplotlib is set up in
bwim/plots.py only, and every ``bwim`` command is one module of bwim/cli/ with the same two
functions."""
from __future__ import annotations

import ast
import pkgutil
import sys
from pathlib import Path

import pytest

import bwim
import bwim.cli
from bwim import plots

PACKAGE = Path(bwim.__file__).resolve().parent
CLI = PACKAGE / "cli"
ENTRY_POINT = PACKAGE / "__main__.py"     # ``python -m bwim``: runs the command line


def imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` or ``from ... import`` statement of ``path`` names (for
    ``from a import b`` both ``a`` and ``a.b``, since ``b`` may be a submodule)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def library_sources() -> list[Path]:
    return [p for p in sorted(PACKAGE.rglob("*.py")) if CLI not in p.parents and p != ENTRY_POINT]


def test_no_library_module_imports_the_command_line():
    offenders = {str(p.relative_to(PACKAGE)): sorted(m for m in imported_modules(p)
                                                     if m == "bwim.cli" or m.startswith("bwim.cli."))
                 for p in library_sources()}
    offenders = {k: v for k, v in offenders.items() if v}
    assert not offenders, f"library modules import from bwim.cli: {offenders}"


def test_matplotlib_is_imported_by_the_plotting_module_only():
    offenders = [str(p.relative_to(PACKAGE)) for p in sorted(PACKAGE.rglob("*.py"))
                 if p != PACKAGE / "plots.py"
                 and any(m == "matplotlib" or m.startswith("matplotlib.") for m in imported_modules(p))]
    assert not offenders, f"matplotlib imported outside bwim/plots.py: {offenders}"


def test_every_command_is_a_cli_module_with_add_parser_and_run():
    modules = {m.name for m in pkgutil.iter_modules([str(CLI)])}
    assert modules == {m.__name__.rsplit(".", 1)[1] for m in bwim.cli.COMMANDS}
    parser = bwim.cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert list(sub.choices) == [m.__name__.rsplit(".", 1)[1] for m in bwim.cli.COMMANDS]
    for module in bwim.cli.COMMANDS:
        assert callable(module.add_parser) and callable(module.run), module.__name__
        name = module.__name__.rsplit(".", 1)[1]
        assert sub.choices[name].get_default("func") is module.run, name


def test_a_figure_without_matplotlib_says_how_to_install_it(monkeypatch):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)       # import matplotlib -> ImportError
    # the hint works from a clone too (``pip install 'bwim[plot]'`` did not: bwim is not on an index)
    with pytest.raises(RuntimeError, match=r"pip install matplotlib") as err:
        plots._pyplot()
    assert "bwim[" not in str(err.value)
