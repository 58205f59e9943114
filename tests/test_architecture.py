"""The library's import graph, read from its source with ``ast`` (function-level imports included): no module
imports itself through others, and each package imports only the packages below it, so that each layer can be
installed, tested and read without the ones above it."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: Lowest first: a package may import those before it, never those after it.
LAYERS = ["pomdp_envs", "rl_common", "offline_data", "futuredd_agent", "baselines", "benchmarking"]
PACKAGES = [name for name in LAYERS if (REPO / name / "__init__.py").exists()]
EXPERIMENTAL = "futuredd_agent.experimental"
#: What is run or tested, never imported by the library.
OUTSIDE = {"scripts", "studies", "tests", "conftest",
           *(path.stem for folder in ("scripts", "studies") for path in (REPO / folder).glob("*.py"))}

#: Known exceptions to the rules; none.
ALLOWED: set[tuple[str, str]] = set()


def library_modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def imported_names(name: str, path: Path) -> list[str]:
    """Every dotted name ``name``'s source imports, anywhere in it; ``from a import b`` gives ``a.b``, which
    resolves to the module ``a.b`` where there is one, else to ``a``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    names = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's package, one level up per extra dot
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *filter(None, [base])])
            names.extend(f"{base}.{alias.name}" for alias in node.names)
    return names


def resolve(dotted: str, modules: dict[str, Path]) -> str | None:
    """The library module a dotted name imports: the longest prefix of it that is one; None outside the library."""
    parts = dotted.split(".")
    for end in range(len(parts), 0, -1):
        if ".".join(parts[:end]) in modules:
            return ".".join(parts[:end])
    return None


def import_graph() -> tuple[dict[str, set[str]], dict[str, list[str]]]:
    """(library module -> the library modules it imports, library module -> what it imports from outside)."""
    modules = library_modules()
    graph, outside = {}, {}
    for name, path in modules.items():
        names = imported_names(name, path)
        graph[name] = {target for target in (resolve(n, modules) for n in names) if target not in (None, name)}
        outside[name] = [n for n in names if n.split(".")[0] in OUTSIDE]
    return graph, outside


def layer(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_the_graph_sees_every_package_and_its_function_level_imports():
    graph, _ = import_graph()
    assert {module.split(".")[0] for module in graph} == set(PACKAGES)
    assert "pomdp_envs.wrappers" in graph["pomdp_envs.tasks"] and "pomdp_envs.tasks" in graph["pomdp_envs.registry"]
    assert "futuredd_agent" in graph["benchmarking.saved"]  # imported inside its functions only


def test_no_module_imports_itself_through_others():
    graph, _ = import_graph()
    assert cycles({module: targets - {t for m, t in ALLOWED if m == module} for module, targets in graph.items()}) == []


def test_each_package_imports_only_the_packages_below_it():
    graph, outside = import_graph()
    upward = sorted((module, target) for module, targets in graph.items() for target in targets
                    if layer(target) > layer(module) and (module, target) not in ALLOWED)
    assert upward == [], "a lower package imports a higher one"
    core_to_experimental = sorted(
        (module, target) for module, targets in graph.items() for target in targets
        if module.split(".")[0] == "futuredd_agent" and not _experimental(module) and _experimental(target)
        and (module, target) not in ALLOWED)
    assert core_to_experimental == [], "futuredd_agent's core imports futuredd_agent.experimental"
    assert {module: names for module, names in outside.items() if names} == {}, "the library imports a script"


def test_the_allowed_arrows_still_exist():
    """An arrow the refactoring has removed leaves the allow-list, so that it cannot come back unnoticed."""
    graph, _ = import_graph()
    assert sorted((m, t) for m, t in ALLOWED if t not in graph.get(m, ())) == []


def _experimental(module: str) -> bool:
    return module == EXPERIMENTAL or module.startswith(EXPERIMENTAL + ".")
