"""The environment is the locked one: every package of requirements.lock and requirements-nodeps.lock installed at
its locked version and nothing else beside the project, and the lock still fits pyproject.toml's ranges (a range
changed without `make lock` is caught here, not on the next fresh machine)."""

import re
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)")
NOT_LOCKED = {"abc-pipeline", "pip"}  # the project itself (editable, on top) and the venv's own installer


def locked(files: tuple[str, ...] = ("requirements.lock", "requirements-nodeps.lock")) -> dict[str, str]:
    pins = {}
    for name in files:
        for line in (ROOT / name).read_text().splitlines():
            if m := PIN.match(line):
                pins[canonicalize_name(m[1])] = m[2]
    return pins


def installed() -> dict[str, str]:
    return {canonicalize_name(d.metadata["Name"]): d.version for d in metadata.distributions()}


def test_every_locked_package_is_installed_at_its_locked_version_and_nothing_else():
    pins, have = locked(), installed()
    assert {"torch", "mujoco", "prefect", "duckdb"} <= pins.keys()
    wrong = {name: (version, have.get(name)) for name, version in pins.items() if have.get(name) != version}
    assert not wrong, f"installed versions differ from requirements.lock (locked, installed): {wrong}"
    extra = have.keys() - pins.keys() - NOT_LOCKED
    assert not extra, f"installed but not in requirements.lock: {sorted(extra)}"


def test_the_lock_fits_the_ranges_of_pyproject():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["dev"]]
    pins = locked(("requirements.lock",))
    for req in wanted:
        name = canonicalize_name(req.name)
        assert name in pins, f"requirements.lock has no {name} (pyproject.toml asks for {req}): run `make lock`"
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"requirements.lock pins {name}=={pins[name]}, outside pyproject.toml's {req}: run `make lock`"
