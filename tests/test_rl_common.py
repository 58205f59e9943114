"""rl_common: the file I/O that every package shares."""

import ast
from pathlib import Path

import rl_common

#: the project's other packages, which all depend on rl_common; it can depend on none of them
PROJECT_PACKAGES = {"pomdp_envs", "offline_data", "futuredd_agent", "baselines", "benchmarking"}


def test_rl_common_imports_no_other_package_of_the_project():
    imported = set()
    for source in Path(rl_common.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(source.read_text())):
            if isinstance(node, ast.Import):
                imported |= {(source.name, alias.name.split(".")[0]) for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                imported.add((source.name, node.module.split(".")[0]))
    assert sorted((name, top) for name, top in imported if top in PROJECT_PACKAGES) == []
