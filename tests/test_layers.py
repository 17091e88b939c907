"""The layer rule of docs/architecture.md, read from the code: which vpsim package may import
which (every import, lazy ones inside functions too), and which packages alone may import
PyBullet and pycolmap."""

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "vpsim"

#: package -> the vpsim packages it may import (besides itself)
MAY_IMPORT = {
    "core": set(),
    "scene": {"core"},
    "plan": {"core", "scene"},
    "fly": {"core", "scene", "fly.sim"},
    "fly.sim": {"core", "scene", "fly"},
    "recon": {"core"},
    "eval": {"core", "scene", "plan", "recon", "fly"},
    "mavlink": {"core", "scene", "plan", "fly"},
    "pipeline": {"core", "scene", "plan", "fly", "recon", "eval"},
    "sweep": {"core", "scene", "eval", "pipeline"},
    "cli": {"core", "scene", "plan", "fly", "recon", "eval", "mavlink", "pipeline", "sweep"},
}
#: third-party packages only some vpsim packages may import
ONLY_IN = {"pybullet": {"fly.sim"}, "pycolmap": {"recon"}, "pymavlink": {"mavlink"},
           "embreex": {"core"}, "highspy": {"plan"}, "distributed": {"sweep"},
           "dask": {"sweep"}}
ARCHITECTURE = PACKAGE.parent / "docs" / "architecture.md"


def package_of(module: str) -> str:
    """The layer of a dotted vpsim module name: vpsim.fly.sim.world -> fly.sim."""
    parts = module.split(".")[1:]
    if parts[:2] == ["fly", "sim"]:
        return "fly.sim"
    return parts[0] if parts else ""


def imports() -> list[tuple[str, str, str]]:
    """(file, its package, imported module) for every import of every vpsim module."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = ".".join(("vpsim", *path.relative_to(PACKAGE).with_suffix("").parts))
        module = module.removesuffix(".__init__")
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module] + ([f"vpsim.{a.name}" for a in node.names]
                                         if node.module == "vpsim" else [])
            else:
                continue
            found += [(str(path.relative_to(PACKAGE.parent)), package_of(module), name)
                      for name in names]
    return found


def test_every_package_imports_only_the_layers_below_it():
    wrong = []
    for path, package, name in imports():
        if package == "" or not name.startswith("vpsim."):
            continue
        target = package_of(name)
        if target in MAY_IMPORT and target != package and target not in MAY_IMPORT[package]:
            wrong.append(f"{path} ({package}) imports {name} ({target})")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("library", sorted(ONLY_IN))
def test_pybullet_pycolmap_and_pymavlink_stay_in_their_packages(library):
    wrong = [f"{path} ({package}) imports {name}" for path, package, name in imports()
             if name.split(".")[0] == library and package not in ONLY_IN[library]]
    assert not wrong, "\n".join(wrong)


def test_the_rule_knows_every_package():
    modules = {".".join(("vpsim", *path.relative_to(PACKAGE).with_suffix("").parts))
               for path in PACKAGE.rglob("*.py") if path != PACKAGE / "__init__.py"}
    unknown = {package_of(m) for m in modules} - set(MAY_IMPORT)
    assert not unknown, unknown


def documented_rule() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """The layer table of docs/architecture.md: (package -> the packages it may import,
    library -> the packages that alone may import it)."""
    text = ARCHITECTURE.read_text(encoding="utf-8")
    table = text[text.index("## The layer rule"):].split("\n## ")[0]
    may, only = {}, {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not re.fullmatch(r"`[\w.]+`", cells[0]):
            continue
        package = cells[0].strip("`")
        may[package] = set(re.findall(r"`([\w.]+)`", cells[1]))
        for library in re.findall(r"`([\w.]+)`", cells[2]):
            only.setdefault(library, set()).add(package)
    return may, only


def test_the_architecture_document_states_the_rule_this_test_checks():
    may, only = documented_rule()
    assert may == MAY_IMPORT
    assert only == ONLY_IN


def test_the_architecture_document_names_every_module():
    text = ARCHITECTURE.read_text(encoding="utf-8")
    missing = [str(path.relative_to(PACKAGE.parent)) for path in sorted(PACKAGE.rglob("*.py"))
               if path.stem != "__init__" and path.parent != PACKAGE
               and f"`{path.stem}`" not in text]
    assert not missing, f"docs/architecture.md does not name {missing}"
