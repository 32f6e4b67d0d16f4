"""The default model is found from a source checkout and from an installed wheel, and ``$MOMA_MODEL``
overrides both. The lookup order is tested on stand-in files; the shipped model itself, once it exists, must
be inside the wheel (a missing one fails, it does not skip)."""

from __future__ import annotations

import json
import shutil
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

from moma_rt import ModelError
from moma_rt.paths import REPO_ROOT
from moma_rt.runtime import session as session_module
from moma_rt.runtime.session import DEFAULT_MODEL_NAME, ModelSession, default_model_path
from tests.runtime_fixtures import default_model, run, tiny_model  # noqa: F401  (fixtures)


@pytest.fixture
def fake_install(tmp_path, monkeypatch):
    """A package folder and a checkout folder for the lookup, both empty, and no $MOMA_MODEL."""
    pkg, repo = tmp_path / "site" / "moma_rt", tmp_path / "checkout"
    (pkg / "models").mkdir(parents=True)
    (repo / "models").mkdir(parents=True)
    monkeypatch.setattr(session_module, "PACKAGE_DIR", pkg)
    monkeypatch.setattr(session_module, "REPO_ROOT", repo)
    monkeypatch.delenv("MOMA_MODEL", raising=False)
    return pkg, repo


def test_lookup_order(fake_install, monkeypatch, tmp_path):
    pkg, repo = fake_install
    with pytest.raises(ModelError) as err:
        default_model_path()
    assert str(pkg / "models") in str(err.value) and str(repo / "models") in str(err.value)
    (repo / "models" / DEFAULT_MODEL_NAME).write_bytes(b"checkout")
    assert default_model_path() == repo / "models" / DEFAULT_MODEL_NAME
    (pkg / "models" / DEFAULT_MODEL_NAME).write_bytes(b"wheel")
    assert default_model_path() == pkg / "models" / DEFAULT_MODEL_NAME  # the installed copy wins
    own = tmp_path / "mine.onnx"
    monkeypatch.setenv("MOMA_MODEL", str(own))
    assert default_model_path() == own  # the environment wins, even before the file exists
    with pytest.raises(ModelError, match="model file not found"):
        ModelSession()


def test_moma_model_environment_variable_feeds_the_retargeter(tiny_model, monkeypatch):
    from moma_rt import Retargeter
    from moma_rt.demo import demo_character, demo_motion

    monkeypatch.setenv("MOMA_MODEL", str(tiny_model))
    result = Retargeter(threads=1).retarget(demo_motion(0.5), demo_character(), optimize=False)
    assert result.report["model"] == str(tiny_model)


def test_checkout_finds_the_default_model(default_model, monkeypatch):
    monkeypatch.delenv("MOMA_MODEL", raising=False)
    found = default_model_path()
    assert found.is_file() and found.samefile(default_model)
    s = ModelSession(threads=1)
    assert s.info.contract_version == "2" and s.info.slots.num_slots > 0  # model v2 ships
    proc = run([sys.executable, "-m", "moma_rt.cli", "info"], env={"MOMA_MODEL": ""})
    assert proc.returncode == 0, proc.stderr
    assert str(found) in proc.stdout or str(default_model) in proc.stdout
    # The shipped model is a fine-tune: its metadata names the run it started from, and `info` says so.
    start = s.info.training.get("init_from")
    assert isinstance(start, dict) and start["step"] > 0
    assert f"starting from {start['path']} ({start['step']} steps)" in proc.stdout
    # Its fill carries the finger coupling (stop 29): ten whole fingers, three link pairs each.
    assert len(s.info.coupling()) == 30
    assert "finger links coupled to the link above (30 link pairs)" in proc.stdout


def _copy_project(dest: Path) -> Path:
    """What a wheel is built from: the top-level files, the package and models/ (the package links to it)."""
    dest.mkdir()
    for p in REPO_ROOT.iterdir():
        if p.is_file() and not p.name.startswith("."):
            shutil.copy2(p, dest / p.name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.tmp")
    shutil.copytree(REPO_ROOT / "moma_rt", dest / "moma_rt", symlinks=True, ignore=ignore)
    shutil.copytree(REPO_ROOT / "models", dest / "models", symlinks=True, ignore=ignore)
    return dest


def test_installed_wheel_finds_the_default_model(default_model, tmp_path):
    src = _copy_project(tmp_path / "project")
    dist = tmp_path / "dist"
    # No build isolation: builds offline with the setuptools already installed.
    proc = run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q",
                "-w", str(dist)], cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    wheels = list(dist.glob("moma_rt-*.whl"))
    assert len(wheels) == 1, list(dist.iterdir())
    with zipfile.ZipFile(wheels[0]) as z:
        names = z.namelist()
        inside = f"moma_rt/models/{DEFAULT_MODEL_NAME}"
        assert inside in names, f"the wheel lacks {inside}: {sorted(n for n in names if 'model' in n)}"
        assert z.read(inside) == default_model.read_bytes()
        assert "moma_rt/data/slots_v1.json" in names
        assert not [n for n in names if n.startswith(("runs/", "tests/", "moma_rt/export/__pycache__"))]

    site = tmp_path / "site"
    proc = run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q", "--target", str(site),
                str(wheels[0])], cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    code = textwrap.dedent('''
        import json, moma_rt
        from moma_rt import Retargeter
        from moma_rt.demo import demo_character, demo_motion
        from moma_rt.runtime.session import default_model_path
        result = Retargeter(threads=1).retarget(demo_motion(0.5), demo_character(), optimize=False)
        print(json.dumps({"package": moma_rt.__file__, "model": str(default_model_path()),
                          "used": result.report["model"]}))
    ''')
    work = tmp_path / "elsewhere"
    work.mkdir()
    proc = run([sys.executable, "-c", code], cwd=work, env={"PYTHONPATH": str(site), "MOMA_MODEL": ""})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    site_real = site.resolve()
    for key in ("package", "model", "used"):
        assert Path(got[key]).resolve().is_relative_to(site_real), (key, got[key])
