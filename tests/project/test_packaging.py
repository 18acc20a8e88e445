"""The package as a user installs it (issue 29): every config file ships as package data, the
root scripts and CI call the set-up and the wheel check. The wheel itself is built, installed
into a clean environment and run from outside the repository by scripts/wheel_check.sh (.ci/run)."""

from __future__ import annotations

import fnmatch

import tomllib

from tests.helpers.paths import REPO


def test_every_packaged_config_file_is_package_data():
    data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["dvlo4d"]
    files = [p.relative_to(REPO / "dvlo4d").as_posix() for p in (REPO / "dvlo4d" / "conf").rglob("*") if p.is_file()]
    assert len(files) > 10
    missing = [
        f
        for f in files
        if not any(fnmatch.fnmatchcase(f, pattern) and f.count("/") == pattern.count("/") for pattern in data)
    ]
    assert not missing, f"add to [tool.setuptools.package-data] in pyproject.toml: {missing}"


def test_the_clone_keeps_conf_paths_and_ci_checks_the_wheel():
    conf = REPO / "conf"
    assert conf.is_symlink() and conf.resolve() == (REPO / "dvlo4d" / "conf").resolve()
    ci = (REPO / ".ci" / "run").read_text()
    assert ci.index("./test.sh") < ci.index("scripts/wheel_check.sh")
    setup = (REPO / "setup.sh").read_text()
    assert "scripts/env.sh" in setup and "dev" in setup and "synth" in setup
    assert "editable_mode=compat" in (REPO / "scripts" / "env.sh").read_text()
