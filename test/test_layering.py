"""The package's layering, read statically from the imports (``ast``), so no import runs.

- ``core/`` is pure computation: it imports no rclpy, no ROS message package and no tool;
- ``node/`` does not import ``tools/`` (ROS argument parsing belongs to ``node/``);
- no tool (a module that ``python -m busenergy_ros <tool>`` starts) imports another tool:
  what two tools share lives in ``core/`` (computation) or in a helper module.

Every ``import`` and ``from ... import`` counts, also those inside functions (lazy imports).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from busenergy_ros.__main__ import TOOLS

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / 'busenergy_ros'
ROS_MODULES = ('rclpy', 'rcl_interfaces', 'std_msgs', 'geometry_msgs', 'sensor_msgs',
               'nav_msgs', 'diagnostic_msgs', 'std_srvs', 'builtin_interfaces')
TOOL_MODULES = frozenset(m for m in TOOLS.values() if m.startswith('busenergy_ros.tools.'))


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix('')
    parts = list(rel.parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def imported_modules(path: Path, package: str | None = None) -> set[str]:
    """Every module ``path`` imports (absolute names; ``from a import b`` gives a and a.b).

    ``package``: the package ``path`` is in (default: from its place in the tree).
    """
    tree = ast.parse(path.read_text(encoding='utf-8'), filename=str(path))
    if package is None:
        package = (module_name(path) if path.name == '__init__.py'
                   else module_name(path).rsplit('.', 1)[0])
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split('.')
                base = base[:len(base) - (node.level - 1)]
                mod = '.'.join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ''
            found.add(mod)
            found.update(f'{mod}.{alias.name}' for alias in node.names)
    return found


def modules_under(folder: str) -> list[Path]:
    return sorted((PACKAGE / folder).rglob('*.py'))


def test_the_rules_see_lazy_and_relative_imports(tmp_path: Path) -> None:
    """The checker itself: an import inside a function and a relative import are found."""
    probe = tmp_path / 'probe.py'
    probe.write_text('def f():\n    from busenergy_ros.tools import replay\n'
                     'from . import fleet\nimport rclpy.node\n', encoding='utf-8')
    found = imported_modules(probe, 'busenergy_ros.tools')
    assert {'busenergy_ros.tools.replay', 'busenergy_ros.tools.fleet', 'rclpy.node'} <= found


def test_tool_modules_are_the_command_line_tools() -> None:
    assert TOOL_MODULES, 'no tools found in busenergy_ros.__main__.TOOLS'
    for name in TOOL_MODULES:
        assert (ROOT / (name.replace('.', '/') + '.py')).is_file(), name


@pytest.mark.parametrize('path', modules_under('core'), ids=lambda p: module_name(p))
def test_core_imports_no_ros_and_no_tools(path: Path) -> None:
    bad = sorted(m for m in imported_modules(path)
                 if m.split('.')[0] in ROS_MODULES or m.startswith('busenergy_ros.tools')
                 or m.startswith('busenergy_ros.node'))
    assert not bad, f'{module_name(path)} imports {bad}'


@pytest.mark.parametrize('path', modules_under('node'), ids=lambda p: module_name(p))
def test_node_imports_no_tools(path: Path) -> None:
    bad = sorted(m for m in imported_modules(path) if m.startswith('busenergy_ros.tools'))
    assert not bad, f'{module_name(path)} imports {bad}'


@pytest.mark.parametrize('name', sorted(TOOL_MODULES))
def test_no_tool_imports_another_tool(name: str) -> None:
    path = ROOT / (name.replace('.', '/') + '.py')
    others = TOOL_MODULES - {name}
    bad = sorted(m for m in imported_modules(path) if m in others)
    assert not bad, f'{name} imports the tool(s) {bad}'


@pytest.mark.parametrize('path', [p for p in modules_under('tools')
                                  if module_name(p) not in TOOL_MODULES],
                         ids=lambda p: module_name(p))
def test_tool_helpers_import_no_tool(path: Path) -> None:
    """A helper module in tools/ (common, fleet_page) is shared, so it imports no tool."""
    bad = sorted(m for m in imported_modules(path) if m in TOOL_MODULES)
    assert not bad, f'{module_name(path)} imports the tool(s) {bad}'


#: The core modules that may see a parameters file: its reader and the typed-settings loader.
PARAMS_FILE_MODULES = frozenset({'busenergy_ros.core.params', 'busenergy_ros.core.settings'})


@pytest.mark.parametrize('path', modules_under('core'), ids=lambda p: module_name(p))
def test_configuration_is_resolved_once_at_the_edge(path: Path) -> None:
    """Issue 9: the core takes typed settings; no constructor unpacks a parameters file.

    Outside :mod:`~busenergy_ros.core.params` and :mod:`~busenergy_ros.core.settings`, no core
    module imports the parameters-file reader or its raw form (``ParamsFile``,
    ``load_params_file``), and no class offers a ``from_params`` constructor.
    """
    name = module_name(path)
    if name in PARAMS_FILE_MODULES:
        return
    raw = {'busenergy_ros.core.params.ParamsFile', 'busenergy_ros.core.params.load_params_file'}
    bad = sorted(imported_modules(path) & raw)
    assert not bad, f'{name} imports {bad}'
    tree = ast.parse(path.read_text(encoding='utf-8'))
    ctors = sorted(f'{cls.name}.{fn.name}' for cls in ast.walk(tree)
                   if isinstance(cls, ast.ClassDef) for fn in cls.body
                   if isinstance(fn, ast.FunctionDef) and fn.name == 'from_params')
    assert not ctors, f'{name} defines {ctors}'
