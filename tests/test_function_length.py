"""No function or method of the library packages is longer than 60 lines, from its ``def`` to its last line."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("pomdp_envs", "rl_common", "offline_data", "futuredd_agent", "baselines", "benchmarking")
MAX_LINES = 60


def too_long(source: str, path: str) -> list[str]:
    """``path:line name (N lines)`` for each function or method of ``source`` over ``MAX_LINES`` lines."""
    found = []
    for node in ast.walk(ast.parse(source, filename=path)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            lines = node.end_lineno - node.lineno + 1  # lineno is the def's line, after any decorators
            if lines > MAX_LINES:
                found.append(f"{path}:{node.lineno} {node.name} ({lines} lines)")
    return found


def test_every_package_is_there():
    for package in PACKAGES:
        assert (REPO / package / "__init__.py").is_file(), package


def test_no_function_is_longer_than_60_lines():
    found = []
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            found += too_long(path.read_text(), str(path.relative_to(REPO)))
    assert not found, f"functions over {MAX_LINES} lines, split them: " + "; ".join(found)


def test_the_check_counts_from_def_to_the_last_line_and_names_nested_functions():
    def body(lines: int, indent: str) -> str:
        return "\n".join(f"{indent}x{i} = {i}" for i in range(lines))

    fits = f"@decorator\ndef fits():\n{body(59, '    ')}\n"  # 60 lines from the def; the decorator is not counted
    assert too_long(fits, "m.py") == []
    nested = f"class C:\n    def method(self):\n        def inner():\n{body(60, ' ' * 12)}\n"
    assert too_long(nested, "m.py") == ["m.py:2 method (62 lines)", "m.py:3 inner (61 lines)"]
