"""The house's rules (ARCHITECTURE.md, Layout), read from the source as an import graph: a role
folder never imports another role or the offline tools, the core imports no role, nothing imports
in a circle (not even through an import inside a function), and the supervisor's side (deploy/ and
the roles' light config modules) starts without torch or gymnasium. Imports under
``if TYPE_CHECKING:`` are for annotations only and never run: they are not edges."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

ROLES = ("actors", "learner", "reward_service", "labeler")
PACKAGES = ("pbrl", *ROLES, "deploy", "offline")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def runtime_nodes(tree: ast.AST):
    """Every node of ``tree`` but those under ``if TYPE_CHECKING:`` (imports for annotations only,
    never run)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            test = getattr(child, "test", None) if isinstance(child, ast.If) else None
            if isinstance(test, ast.Name) and test.id == "TYPE_CHECKING":
                stack.extend(child.orelse)
            else:
                stack.append(child)


def import_graph() -> dict[str, set[str]]:
    """module -> the project's modules (and names in them) it imports, anywhere in its body that
    runs (a function's imports included)."""
    graph = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            imported = set()
            for node in runtime_nodes(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    imported.update(alias.name for alias in node.names)
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    imported.add(node.module)
                    imported.update(f"{node.module}.{alias.name}" for alias in node.names)
            graph[module_name(path)] = {m for m in imported if m.split(".")[0] in PACKAGES}
    return graph


GRAPH = import_graph()


def imports_across(source: str, allowed) -> list[str]:
    return [f"{module} imports {target}" for module, targets in sorted(GRAPH.items())
            if module.split(".")[0] == source for target in sorted(targets)
            if target.split(".")[0] != source and not allowed(target)]


def test_the_graph_sees_every_package():
    assert {m.split(".")[0] for m in GRAPH} == set(PACKAGES)
    assert "reward_service.service" in GRAPH and "pbrl.bus.session" in GRAPH["reward_service.service"]


def test_the_core_imports_no_role_deploy_or_offline_tool():
    assert imports_across("pbrl", lambda target: False) == []


@pytest.mark.parametrize("role", ROLES)
def test_a_role_imports_only_the_core(role):
    assert imports_across(role, lambda target: target.split(".")[0] == "pbrl") == []


def test_deploy_reads_only_the_roles_light_config_modules():
    def allowed(target: str) -> bool:
        top, _, rest = target.partition(".")
        return top == "pbrl" or (top in ROLES and rest.split(".")[0] == "config")
    assert imports_across("deploy", allowed) == []


def test_nothing_imports_in_a_circle():
    modules = set(GRAPH)
    edges = {m: sorted(t for t in targets if t in modules and t != m) for m, targets in GRAPH.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles = []

    def visit(v: str) -> None:   # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
            if len(component) > 1:
                circles.append(sorted(component))

    for module in sorted(edges):
        if module not in index:
            visit(module)
    assert circles == []


def test_the_supervisors_side_starts_without_torch_or_gymnasium():
    light = ["deploy.local", "deploy.launch", "deploy.supervisor", "deploy.resume", "deploy.methods",
             "deploy.roles", "pbrl.cli", *(f"{role}.config" for role in ROLES)]
    code = (f"import sys; import {', '.join(light)}; "
            "print(sorted(m for m in ('torch', 'gymnasium', 'mujoco') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
