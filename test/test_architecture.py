"""The layers of docs/ARCHITECTURE.md, read from the code's own imports with ``ast``."""
import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ('sim_bridge', 'training', 'dnce_ros')  # lowest layer first
LAYER = {name: rank for rank, name in enumerate(PACKAGES)}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for package in PACKAGES for p in (ROOT / package).rglob('*.py')}


def imports_of(path: Path, modules) -> set[str]:
    """Every project module ``path`` imports, at module level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # ``from a.b import c`` imports a.b.c where c is a module, else a.b.
            names = [f'{node.module}.{alias.name}' if f'{node.module}.{alias.name}' in modules
                     else node.module for alias in node.names]
        else:
            continue
        found.update(n for n in names if n in modules)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = project_modules()
    return {name: imports_of(path, modules) for name, path in modules.items()}


def test_no_module_imports_a_higher_layer():
    upward = [f'{src} imports {dst}' for src, dsts in import_graph().items() for dst in dsts
              if LAYER[dst.split('.')[0]] > LAYER[src.split('.')[0]]]
    assert not upward, upward


def test_no_import_circle():
    graph = import_graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(node, stack):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    assert not cycles, [' -> '.join(c) for c in cycles]


def test_package_init_files_import_nothing_of_the_project():
    # A package __init__ that imports its children hides circles behind the package name.
    modules = project_modules()
    busy = [name for name, path in modules.items()
            if path.name == '__init__.py' and imports_of(path, modules)]
    assert not busy, busy


def test_the_graph_sees_known_edges():
    # Guards the checks above against reading nothing.
    graph = import_graph()
    assert 'sim_bridge.wire' in graph['dnce_ros.nodes.policy_node']
    assert 'sim_bridge.tasks' in graph['training.agent']


def test_policy_node_imports_no_torch_gymnasium_mujoco_or_metaworld():
    heavy = ('torch', 'gymnasium', 'mujoco', 'metaworld')
    code = ('import sys, dnce_ros.nodes.policy_node; '
            f'print(",".join(m for m in {heavy!r} if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout.strip()
    assert out == '', f'importing policy_node loaded {out}'
