"""The package layout: every import (lazy ones included) goes down the data flow, and none forms a cycle.

Layers, bottom to top (a module may import its own layer and the ones below, never above):

0. ``sets``, ``lqr``: boxes and matrix equations
1. ``plants``: the models
2. ``nn``: policy and Lyapunov networks
3. ``problem``, ``rollout``: the control problem and closed/open-loop rollouts
4. ``evaluation``, ``comparison``, ``baselines``, ``training``: what works on plain objects
5. ``run``: config, building, the run folder, training into it, evaluating it
6. ``certificates``, ``figures``, ``report``, ``export``, ``integrations``: what reads a run (or
   hands a problem or a policy to another library: Gymnasium)
7. ``cli``: the command line (and ``__main__``, ``python -m nldpc``)
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import nldpc

PKG = Path(nldpc.__file__).resolve().parent
LAYERS = {
    "sets": 0, "lqr": 0,
    "plants": 1,
    "nn": 2,
    "problem": 3, "rollout": 3,
    "evaluation": 4, "comparison": 4, "baselines": 4, "training": 4,
    "run": 5,
    "certificates": 6, "figures": 6, "report": 6, "export": 6, "integrations": 6,
    "cli": 7, "__main__": 7,
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["nldpc", *parts])


def _imports(path: Path) -> set[str]:
    """Every nldpc module ``path`` imports, at module level or inside functions."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("nldpc"):
                continue
            out.add(target)
            for alias in node.names:  # "from . import x" may name a submodule
                sub = f"{target}.{alias.name}"
                if (PKG.joinpath(*sub.split(".")[1:]).with_suffix(".py")).is_file():
                    out.add(sub)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("nldpc"))
    out.discard(name)
    return out


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in PKG.rglob("*.py")}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.get(parts[1]) if len(parts) > 1 else None


def test_every_top_level_module_and_package_has_a_layer():
    names = {p.stem if p.is_file() else p.name for p in PKG.iterdir()
             if (p.suffix == ".py" and p.name != "__init__.py") or (p.is_dir() and (p / "__init__.py").is_file())}
    assert names == set(LAYERS), sorted(names ^ set(LAYERS))


def test_no_import_goes_up_the_data_flow():
    upward = []
    for module, targets in _graph().items():
        here = _layer(module)
        if here is None:  # nldpc/__init__.py: the public API re-exports every layer
            continue
        for t in targets:
            there = _layer(t)
            if t == "nldpc":
                continue
            if there is None or there > here:
                upward.append(f"{module} (layer {here}) imports {t} (layer {there})")
    assert not upward, "\n".join(sorted(upward))


def test_no_import_cycle():
    graph = _graph()
    graph.pop("nldpc", None)
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            nxt = nxt if nxt in graph else nxt.rsplit(".", 1)[0]
            if nxt not in graph or nxt == "nldpc":
                continue
            if state.get(nxt) == 1:
                cycles.append([*stack[stack.index(nxt):], nxt] if nxt in stack else [node, nxt])
            elif nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    # A package's __init__ re-exporting its own submodules is not a cycle of the code.
    real = [c for c in cycles
            if not any(a.startswith(b + ".") or b.startswith(a + ".") for a, b in zip(c, c[1:], strict=False))]
    assert not real, "\n".join(" -> ".join(c) for c in real)


@pytest.mark.parametrize("package", ["nn", "plants", "training", "run", "certificates", "baselines", "export",
                                     "figures"])
def test_each_subpackage_names_its_public_names(package):
    mod = __import__(f"nldpc.{package}", fromlist=["__all__"])
    assert mod.__all__, package
    missing = [n for n in mod.__all__ if not hasattr(mod, n)]
    assert not missing, missing
