"""requirements.lock (the versions the suite passed with, installed by the README's
commands and CI) agrees with pyproject.toml, and is what this environment runs."""

import importlib.metadata
import pathlib
import re
import tomllib

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = pathlib.Path(__file__).resolve().parents[1]


def locked() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        line = line.split("#")[0].strip()
        if not line:
            continue
        match = re.fullmatch(r"([A-Za-z0-9_.\-]+)==([^\s;]+)", line)
        assert match, f"requirements.lock: {line!r} is not an exact NAME==VERSION pin"
        name = canonicalize_name(match.group(1))
        assert name not in pins, f"requirements.lock pins {name} twice"
        pins[name] = Version(match.group(2))
    return pins


# Extras the lock does not cover: `bench` (torch, for make bench's side by side) is
# installed by hand where wanted, never by the README's commands or CI.
UNLOCKED_EXTRAS = ("bench",)


def declared() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = list(project["dependencies"])
    for name, extra in project.get("optional-dependencies", {}).items():
        if name not in UNLOCKED_EXTRAS:
            requirements += extra
    return [Requirement(r) for r in requirements]


def test_every_dependency_is_locked_within_its_bounds():
    pins = locked()
    for requirement in declared():
        name = canonicalize_name(requirement.name)
        assert name in pins, f"{requirement} (pyproject.toml) is not in requirements.lock"
        assert requirement.specifier.contains(pins[name], prereleases=True), (
            f"requirements.lock pins {name}=={pins[name]}, outside pyproject.toml's {requirement}"
        )


def test_this_environment_runs_the_locked_versions():
    for name, version in locked().items():
        installed = Version(importlib.metadata.version(name))
        assert installed == version, (
            f"{name} {installed} is installed, requirements.lock pins {version} (make test "
            "reinstalls when the lock changes; make lock refreshes it)"
        )
