"""The built package: the wheel and the sdist hold every config and map, and the configs are
found through the installed package (not through the checkout).

Builds with the venv's setuptools (`--no-build-isolation`: nothing is downloaded).
"""

from __future__ import annotations

import fcntl
import hashlib
import shutil
import subprocess
import sys
import tarfile
import tempfile
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _repo_data_files() -> set[str]:
    """Every config and map of the checkout, as paths inside the installed package."""
    confs = {f"hybridq/conf/{p.relative_to(REPO / 'conf')}" for p in REPO.glob("conf/**/*.yaml")}
    maps = {
        f"hybridq/{p.relative_to(REPO / 'hybridq')}"
        for p in (REPO / "hybridq" / "maps").rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    }
    return confs | maps


def _pip_wheel(source: Path, out: Path) -> Path:
    # setuptools builds in SOURCE/build: two xdist workers building the same source at once
    # would trip over each other's files, so they take turns
    key = hashlib.sha256(str(source.resolve()).encode()).hexdigest()[:16]
    lock = Path(tempfile.gettempdir()) / f"hybridq-wheel-{key}.lock"
    with open(lock, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        # setuptools copies into SOURCE/build/lib and packs what is there: a module deleted
        # since an earlier build would still be in the wheel
        shutil.rmtree(source / "build", ignore_errors=True)
        subprocess.run(
            [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
             str(source), "-w", str(out)],
            check=True, capture_output=True, cwd=out,
        )  # fmt: skip
    (wheel,) = out.glob("hybridq-*.whl")
    return wheel


@pytest.fixture(scope="module")
def wheel_names(tmp_path_factory) -> set[str]:
    out = tmp_path_factory.mktemp("wheel")
    with zipfile.ZipFile(_pip_wheel(REPO, out)) as z:
        return set(z.namelist())


def test_wheel_holds_every_config_and_map(wheel_names):
    wanted = _repo_data_files()
    assert any(name.startswith("hybridq/maps/movingai/") for name in wanted)
    assert len([n for n in wanted if n.startswith("hybridq/conf/")]) >= 20
    missing = sorted(wanted - wheel_names)
    assert not missing, f"not in the wheel: {missing}"
    assert "hybridq/conf/__init__.py" in wheel_names


def test_wheel_holds_every_module(wheel_names):
    """The package list in pyproject.toml is explicit: a new subpackage must be added there."""
    modules = {
        p.relative_to(REPO).as_posix()
        for p in (REPO / "hybridq").rglob("*.py")
        if "__pycache__" not in p.parts
    }
    missing = sorted(modules - wheel_names)
    assert not missing, f"not in the wheel (add the package to pyproject.toml): {missing}"


def test_wheel_has_license_and_console_scripts(wheel_names):
    info = next(n for n in wheel_names if n.endswith(".dist-info/entry_points.txt"))
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in wheel_names)
    assert info  # the scripts themselves are checked in the installed metadata below


def test_console_scripts_point_at_functions():
    from importlib import import_module
    from importlib.metadata import entry_points

    scripts = {ep.name: ep for ep in entry_points(group="console_scripts") if "hybridq" in ep.name}
    assert {"hybridq-train", "hybridq-evaluate", "hybridq-plan"} <= set(scripts)
    for ep in scripts.values():
        module, _, attr = ep.value.partition(":")
        assert callable(getattr(import_module(module), attr)), ep.value


def test_sdist_builds_the_same_package(tmp_path, wheel_names):
    build = "import sys, setuptools.build_meta as b; print(b.build_sdist(sys.argv[1]))"
    done = subprocess.run(
        [sys.executable, "-c", build, str(tmp_path)],
        check=True, capture_output=True, text=True, cwd=REPO,
    )  # fmt: skip
    name = done.stdout.strip().splitlines()[-1]
    with tarfile.open(tmp_path / name) as tar:
        tar.extractall(tmp_path / "src", filter="data")
    (source,) = (tmp_path / "src").iterdir()
    assert (source / "LICENSE").is_file() and (source / "conf" / "config.yaml").is_file()
    out = tmp_path / "from_sdist"
    out.mkdir()
    with zipfile.ZipFile(_pip_wheel(source, out)) as z:
        from_sdist = set(z.namelist())
    assert from_sdist == wheel_names


def test_configs_are_found_through_the_package():
    import hybridq.conf
    from hybridq.conf import CONF_DIR

    from hybridq.world.env_configs import ENV_CONF_DIR, env_names

    assert CONF_DIR == Path(hybridq.conf.__file__).resolve().parent
    assert ENV_CONF_DIR == CONF_DIR / "env"
    assert {"static8", "dynamic35"} <= set(env_names())


def test_user_facing_text_points_only_inside_the_checkout():
    """README, docs, notebooks and config comments: no paths outside the repo, no SPEC.md
    (the spec is docs/spec.md), no internal issue numbers."""
    import re

    pattern = re.compile(r"\.\./shared|shared/(reference|data)|SPEC\.md|[Ii]ssue [0-9]+")
    files = [REPO / "README.md", REPO / "ARCHITECTURE.md"]
    files += [
        *REPO.glob("docs/*.md"),
        *REPO.glob("notebooks/*.ipynb"),
        *REPO.glob("conf/**/*.yaml"),
    ]
    assert (REPO / "docs" / "spec.md").is_file() and (REPO / "docs" / "performance.md").is_file()
    hits = [
        f"{p.relative_to(REPO)}:{n}"
        for p in files
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not hits, hits
