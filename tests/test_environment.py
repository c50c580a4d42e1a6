"""The pinned environment: constraints.txt, which scripts/setup_env.sh installs under, agrees with
pyproject.toml's ranges and with what is installed, so a fresh checkout reproduces this one."""

from __future__ import annotations

import os
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]


def pins() -> dict[str, str]:
    """``{canonical name: version}`` of every ``name==version`` line of constraints.txt."""
    out = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep, f"constraints.txt: {line!r} is not an exact pin (name==version)"
            out[canonicalize_name(name)] = version
    return out


def direct_requirements() -> list[Requirement]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    deps = project["dependencies"] + [d for group in project["optional-dependencies"].values() for d in group]
    return [Requirement(d) for d in deps]


def test_every_direct_dependency_is_pinned_inside_its_range():
    pinned = pins()
    for req in direct_requirements():
        name = canonicalize_name(req.name)
        assert name in pinned, f"{req.name} is a dependency in pyproject.toml but not pinned: run `make lock`"
        assert req.specifier.contains(pinned[name], prereleases=True), (
            f"constraints.txt pins {req.name}=={pinned[name]}, outside pyproject.toml's {req.specifier}: "
            "run `make lock` after installing within the range"
        )


@pytest.mark.skipif(bool(os.environ.get("SFM_UNPINNED")), reason="installed within the ranges, not the pins")
def test_the_installed_environment_is_the_pinned_one():
    differs = {}
    for name, version in pins().items():
        try:
            installed = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue  # a pin this platform does not need (CUDA wheels off Linux, say)
        if installed != version:
            differs[name] = (installed, version)
    assert not differs, (
        f"installed (left) against constraints.txt (right): {differs}; `make setup` installs the pins, "
        "`make lock` pins a deliberate upgrade"
    )
