"""The package data a non-editable install needs is declared in pyproject.toml."""
import fnmatch
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {"bytemini": ROOT / "envs" / "bytemini", "recipes": ROOT / "recipes"}


def _declared(package):
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return data["tool"]["setuptools"]["package-data"].get(package, [])


def _covered(package, rel):
    return any(fnmatch.fnmatch(rel, pattern) and rel.count("/") == pattern.count("/")
               for pattern in _declared(package))


def test_native_tick_source_and_hydra_configs_are_package_data():
    # the native loop is compiled from its C source at first use; Hydra composes the yaml files
    needed = {"bytemini": sorted(p for p in PACKAGE_DIRS["bytemini"].rglob("*.c")),
              "recipes": sorted(p for p in PACKAGE_DIRS["recipes"].rglob("*.yaml"))}
    assert needed["bytemini"] and len(needed["recipes"]) >= 5
    for package, files in needed.items():
        for f in files:
            rel = f.relative_to(PACKAGE_DIRS[package]).as_posix()
            assert _covered(package, rel), f"{package}/{rel} is not declared as package data in pyproject.toml"
