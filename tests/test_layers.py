"""Layers import downward only: every import in src/robloc (at the top of a module, inside a function, or named
in a package's lazy map, ``robloc.lazy_attributes``) goes to the module's own layer or to one beneath it.

The layers, lowest first (``LAYERS``; each may import the layers it sits on and everything beneath those):

    base      errors, fileio, system, camera, warp, weights, metrics, visualize, images: leaves
    robots    what a robot is                                        on base
    fit       the kinematic fit                                      on robots
    render    render/, groundtruth, refine (render-and-compare)      on fit
    dataset   the on-disk format, generation, decoded split parts    on render
    model     networks                                               on dataset
    train     losses, the loop, checkpoints                          on model (not infer, not evaluate)
    infer     the Localiser and its stages                           on model (not train)
    evaluate  infer run on a data set, scored and reported           on infer (not train)
    ros       bags in and out                                        on infer
    pipeline  model cards, gate choice, hard negatives               on train, evaluate, ros
    cli       cli.py, and the package's lazy public names            on pipeline

A module whose layer is not in the table fails the test too: say where a new module sits by adding it here.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parent.parent / "src"
PUBLIC_NAMES = "robloc:lazy"  # the top package's lazy map (``robloc.Localiser``): the public face, at the top

# layer: (modules it holds, by dotted prefix; the layers it sits on)
LAYERS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "base": (
        ("robloc", "robloc.errors", "robloc.fileio", "robloc.system", "robloc.camera", "robloc.warp",
         "robloc.weights", "robloc.metrics", "robloc.visualize",
         # reading a user's image (cv2, PIL, errors only): the data set importer reads photos as predict does
         "robloc.images"),
        (),
    ),
    "robots": (("robloc.robots",), ("base",)),
    "fit": (("robloc.fit",), ("robots",)),
    "render": (("robloc.render", "robloc.groundtruth", "robloc.refine"), ("fit",)),
    "dataset": (("robloc.dataset",), ("render",)),
    "model": (("robloc.model",), ("dataset",)),
    "train": (("robloc.train",), ("model",)),
    "infer": (("robloc.infer",), ("model",)),
    "evaluate": (("robloc.evaluate",), ("infer",)),
    "ros": (("robloc.ros",), ("infer",)),
    "pipeline": (("robloc.pipeline",), ("train", "evaluate", "ros")),
    "cli": (("robloc.cli", PUBLIC_NAMES), ("pipeline",)),
}  # fmt: skip


@dataclass(frozen=True)
class Import:
    module: str  # the importing module (PUBLIC_NAMES for the top package's lazy map)
    target: str  # the robloc module imported
    line: int


def layer_of(module: str, layers=LAYERS) -> str | None:
    """The layer of ``module``: that of the longest prefix naming it (``robloc.infer.settings`` is
    ``robloc.infer``'s; ``robloc`` names the top package alone), None where the table does not say."""
    best, best_len = None, -1
    for name, (prefixes, _) in layers.items():
        for p in prefixes:
            if (module == p or (p != "robloc" and module.startswith(p + "."))) and len(p) > best_len:
                best, best_len = name, len(p)
    return best


def allowed(layer: str, layers=LAYERS) -> set[str]:
    """The layers ``layer`` may import: itself and, transitively, those it sits on."""
    seen, todo = set(), [layer]
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo.extend(layers[name][1])
    return seen


def module_names(src: Path) -> dict[str, Path]:
    """Every module under ``src/robloc``, by dotted name (a package by its own name)."""
    out = {}
    for path in sorted((src / "robloc").rglob("*.py")):
        parts = path.relative_to(src).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def lazy_map(tree: ast.Module, package: str) -> dict[str, str] | None:
    """The names a package's ``__getattr__ = lazy_attributes(__name__, {...})`` imports on first use, and from
    where: a dict literal, a module-level dict literal by name, or a comprehension over one
    (``f"{__name__}.{module}"``)."""
    for node in tree.body:
        call = node.value if isinstance(node, ast.Assign) else None
        if not (isinstance(call, ast.Call) and getattr(call.func, "id", None) == "lazy_attributes"):
            continue
        where = call.args[1]
        if isinstance(where, ast.Dict):
            return {ast.literal_eval(k): ast.literal_eval(v) for k, v in zip(where.keys, where.values, strict=True)}
        if isinstance(where, ast.Name):  # a module-level dict literal of full module names
            (literal,) = [n.value for n in tree.body if isinstance(n, ast.Assign)
                          and any(getattr(t, "id", None) == where.id for t in n.targets)]  # fmt: skip
            return ast.literal_eval(literal)
        if isinstance(where, ast.DictComp) and isinstance(where.generators[0].iter, ast.Call):
            source = where.generators[0].iter.func.value.id  # _LAZY in ``_LAZY.items()``
            (literal,) = [n.value for n in tree.body if isinstance(n, ast.Assign)
                          and any(getattr(t, "id", None) == source for t in n.targets)]  # fmt: skip
            prefix = f"{package}." if isinstance(where.value, ast.JoinedStr) else ""
            return {k: prefix + v for k, v in ast.literal_eval(literal).items()}
        raise AssertionError(f"{package}: a lazy_attributes map this test cannot read ({ast.dump(where)[:80]})")
    return None


def collect_imports(src: Path) -> tuple[list[Import], set[str]]:
    """Every import of a robloc module in ``src/robloc``, wherever it is written, and the modules there."""
    modules = module_names(src)
    trees = {name: ast.parse(path.read_text(), str(path)) for name, path in modules.items()}
    lazy = {name: m for name, tree in trees.items() if (m := lazy_map(tree, name)) is not None}

    def resolve(package: str, name: str) -> str:
        if f"{package}.{name}" in modules:  # a submodule
            return f"{package}.{name}"
        return lazy.get(package, {}).get(name, package)  # a lazy name goes to its module

    found = []
    for name, tree in trees.items():
        is_package = modules[name].name == "__init__.py"
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found += [Import(name, a.name, node.lineno) for a in node.names if a.name.split(".")[0] == "robloc"]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the package the module is in
                    here = name.split(".") if is_package else name.split(".")[:-1]
                    base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else []))
                if base.split(".")[0] == "robloc":
                    found += [Import(name, resolve(base, a.name), node.lineno) for a in node.names]
        for target in lazy.get(name, {}).values():
            found.append(Import(PUBLIC_NAMES if name == "robloc" else name, target, 0))
    return found, set(modules)


def violations(imports: list[Import], modules: set[str], layers=LAYERS) -> list[str]:
    """One readable line per import of a higher (or a sibling) layer, and per module without a layer."""
    out = [f"{m}: no layer says where it sits; add it to LAYERS in tests/test_layers.py"
           for m in sorted(modules) if layer_of(m, layers) is None]  # fmt: skip
    for imp in imports:
        mine, theirs = layer_of(imp.module, layers), layer_of(imp.target, layers)
        if mine is None or theirs is None or theirs in allowed(mine, layers):
            continue
        where = f"line {imp.line}" if imp.line else "its lazy map"
        below = ", ".join(sorted(allowed(mine, layers) - {mine}))
        out.append(f"{imp.module} (layer {mine}) imports {imp.target} (layer {theirs}) at {where}; "
                   f"{mine} may import only itself and {below or 'nothing'}")  # fmt: skip
    return list(dict.fromkeys(out))  # one line per (module, import, line), not per name imported


def test_every_module_imports_only_its_own_layer_or_lower():
    imports, modules = collect_imports(SRC)
    assert len(imports) > 100  # the walk found the imports (a broken parser would pass any table)
    problems = violations(imports, modules)
    assert not problems, "imports that go up the layers:\n" + "\n".join(problems)


def test_the_lazy_maps_and_imports_inside_functions_are_read():
    imports, _ = collect_imports(SRC)
    pairs = {(i.module, i.target) for i in imports}
    assert (PUBLIC_NAMES, "robloc.infer.api") in pairs  # robloc.Localiser, from the top package's lazy map
    assert ("robloc.infer", "robloc.infer.onnx") in pairs  # infer's comprehension over _LAZY
    assert ("robloc.cli", "robloc.train.loop") in pairs  # cli imports inside its commands
    assert ("robloc.evaluate.run", "robloc.evaluate.plots") in pairs  # ``from robloc.evaluate import plots``


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("from robloc.infer.api import Localiser\n", "robloc.dataset.fake (layer dataset) imports robloc.infer.api"),
        ("def f():\n    import robloc.train.loop\n", "robloc.dataset.fake (layer dataset) imports robloc.train.loop"),
        ("from robloc import Localiser\n", "robloc.dataset.fake (layer dataset) imports robloc.infer.api"),
        ("from ..infer import Localiser\n", "robloc.dataset.fake (layer dataset) imports robloc.infer.api"),
    ],
)
def test_an_upward_import_is_caught_and_named(tmp_path, source, expected):
    """A fake tree: the top package with its lazy map, infer with its own, and a dataset module importing up."""
    pkg = tmp_path / "robloc"
    for folder in ("dataset", "infer", "train"):
        (pkg / folder).mkdir(parents=True)
        (pkg / folder / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text('__getattr__ = lazy_attributes(__name__, {"Localiser": "robloc.infer.api"})\n')
    (pkg / "infer" / "__init__.py").write_text(
        '_LAZY = {"Localiser": "api"}\n'
        '__getattr__ = lazy_attributes(__name__, {n: f"{__name__}.{m}" for n, m in _LAZY.items()})\n'
    )
    (pkg / "infer" / "api.py").write_text("from robloc.dataset import fake\n")  # downward: fine
    (pkg / "train" / "loop.py").write_text("")
    (pkg / "dataset" / "fake.py").write_text(source)
    problems = violations(*collect_imports(tmp_path))
    assert len(problems) == 1 and problems[0].startswith(expected), problems
    assert "dataset may import only itself and base, fit, render, robots" in problems[0]


def test_a_module_without_a_layer_is_named(tmp_path):
    (tmp_path / "robloc" / "newthing").mkdir(parents=True)
    (tmp_path / "robloc" / "__init__.py").write_text("")
    (tmp_path / "robloc" / "newthing" / "__init__.py").write_text("")
    assert violations(*collect_imports(tmp_path)) == [
        "robloc.newthing: no layer says where it sits; add it to LAYERS in tests/test_layers.py"
    ]


def test_siblings_do_not_import_each_other():
    """train and infer both sit on model; neither may import the other, and evaluate may not import train."""
    assert "infer" not in allowed("train") and "train" not in allowed("infer")
    assert "train" not in allowed("evaluate") and "evaluate" not in allowed("train")
    assert {"train", "infer", "evaluate", "ros"} <= allowed("pipeline")


def test_training_imports_neither_inference_nor_evaluation_nor_plotting():
    """What keeps ``import robloc.train.loop`` cheap (about 0.2 s over torch): none of these loads with it."""
    heavy = ("robloc.infer", "robloc.evaluate", "robloc.pipeline", "matplotlib", "scipy.spatial", "scipy.optimize",
             "mujoco", "torch.utils.tensorboard", "onnxruntime")  # fmt: skip
    code = f"import sys, robloc.train.loop; print(sorted(m for m in sys.modules if m.startswith({heavy!r})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", f"import robloc.train.loop also imports {out.strip()}"
