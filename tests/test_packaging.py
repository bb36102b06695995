"""Packaging: pyproject lists every package and data folder of the tree (an installed torchsph
would miss an unlisted one; conf/ ships as torchsph.conf for Hydra's pkg:// search path)."""

from __future__ import annotations

import tomllib

from tests.conftest import REPO


def _folder(name: str):
    parts = name.split(".")
    if parts[:2] == ["torchsph", "conf"]:
        return REPO.joinpath("conf", *parts[2:])
    return REPO.joinpath(*parts)


def test_every_package_and_data_folder_is_listed():
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    assert cfg["package-dir"]["torchsph.conf"] == "conf"
    found = set()
    for root, rel in ((REPO / "torchsph", ("torchsph",)), (REPO / "conf", ("torchsph", "conf"))):
        for d in [root, *(p for p in root.rglob("*") if p.is_dir())]:
            if d.name == "__pycache__" or not any(f.is_file() for f in d.iterdir()):
                continue
            found.add(".".join((*rel, *d.relative_to(root).parts)))
    assert found - listed == set(), f"folders missing from pyproject: {sorted(found - listed)}"
    gone = sorted(n for n in listed if not _folder(n).is_dir())
    assert not gone, f"listed but absent: {gone}"
