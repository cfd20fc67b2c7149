"""The layout's two rules, checked on the source (every import statement, in-function ones included):
no private name is imported from another module, and the folders import each other without a cycle."""

import ast
from pathlib import Path

ROOT = Path(__file__).parent  # resvla/


def _imports():
    """(file, line, imported module, names) for every `import resvla…` / `from resvla… import …` outside tests."""
    for path in sorted(ROOT.rglob("*.py")):
        if path.name.endswith("_test.py") or "testdata" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("resvla"):
                yield path, node.lineno, node.module, [a.name for a in node.names]
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("resvla"):
                        yield path, node.lineno, a.name, []


def _part(module_or_path) -> str:
    """The folder (or top-level module) a module belongs to: resvla.eval.compare → eval, resvla.flow → flow."""
    parts = module_or_path.split(".") if isinstance(module_or_path, str) else \
        module_or_path.relative_to(ROOT.parent).with_suffix("").parts
    return parts[1] if len(parts) > 1 else "resvla"


def test_no_private_name_is_imported_across_modules():
    bad = [f"{p.relative_to(ROOT.parent)}:{line} imports {n} from {m}" for p, line, m, names in _imports()
           for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, "\n".join(bad)


def test_the_folders_import_each_other_without_a_cycle():
    edges: dict[str, set[str]] = {}
    where: dict[tuple[str, str], str] = {}
    for path, line, module, _ in _imports():
        src, dst = _part(path), _part(module)
        if src != dst and dst != "resvla":
            edges.setdefault(src, set()).add(dst)
            where.setdefault((src, dst), f"{path.relative_to(ROOT.parent)}:{line}")

    def cycle_from(node, stack):
        for nxt in sorted(edges.get(node, ())):
            if nxt in stack:
                loop = stack[stack.index(nxt):] + [nxt]
                return [where[(a, b)] for a, b in zip(loop, loop[1:])]
            found = cycle_from(nxt, stack + [nxt])
            if found:
                return found
        return None

    for start in sorted(edges):
        found = cycle_from(start, [start])
        assert found is None, "folder import cycle: " + " → ".join(found)
