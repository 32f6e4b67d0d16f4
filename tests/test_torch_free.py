"""The runtime works with torch absent: ``import moma_rt``, the Retargeter with the optimizer and the
``moma-retarget`` CLI run in a subprocess where importing torch raises ImportError. Importing the serving
package loads neither torch nor matplotlib nor the tools (``moma_rt.evaluation``, ``moma_rt.preview``). And
statically: no module outside ``moma_rt/export`` imports torch, and nothing under ``moma_rt/runtime`` imports
the tools or the export side."""

from __future__ import annotations

import ast
import os
import shutil
import sys
import textwrap
from pathlib import Path

import pytest

from moma_rt.paths import PACKAGE_DIR
from tests.runtime_fixtures import run, tiny_model  # noqa: F401  (fixture)

# A meta-path finder that refuses torch and everything under it, installed at interpreter start-up.
BLOCKER = '''
import sys

class _NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by the torch-free test)", name=name)
        return None

sys.meta_path.insert(0, _NoTorch())
'''


@pytest.fixture
def no_torch_env(tmp_path) -> dict:
    site = tmp_path / "no_torch"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCKER)
    path = os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH", "")) if p)
    return {"PYTHONPATH": path, "PYTHONNOUSERSITE": "1"}


def test_blocker_really_blocks_torch(no_torch_env):
    # Without this the tests below could pass for the wrong reason.
    pytest.importorskip("torch")
    code = "try:\n    import torch\nexcept ImportError:\n    print('blocked')\n"
    proc = run([sys.executable, "-c", code], env=no_torch_env)
    assert proc.stdout.strip() == "blocked", proc.stdout + proc.stderr


def test_library_runs_without_torch(tiny_model, no_torch_env, tmp_path):
    code = textwrap.dedent(f'''
        import sys
        import moma_rt, moma_rt.runtime
        from moma_rt import Retargeter
        from moma_rt.demo import demo_character, demo_motion
        clip = demo_motion(1.0)
        result = Retargeter({str(tiny_model)!r}, threads=1).retarget(clip, demo_character(), optimize=True)
        assert result.motion.num_frames == clip.num_frames
        assert isinstance(result.report["optimizer"], dict), result.report["optimizer"]
        result.save({str(tmp_path / "out.glb")!r})
        import moma_rt.export as export_package  # the package itself stays importable; its modules need torch
        bad = [m for m in sys.modules if m == "torch" or m.startswith("torch.")]
        assert not bad, bad
        print("ok", result.report["optimizer"]["fie_before"], result.report["optimizer"]["fie_after"])
    ''')
    proc = run([sys.executable, "-c", code], cwd=tmp_path, env=no_torch_env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("ok")
    assert (tmp_path / "out.glb").stat().st_size > 0


SERVING_IMPORT = textwrap.dedent('''
    import sys
    import moma_rt.runtime
    import moma_rt.runtime.cli, moma_rt.runtime.retargeter, moma_rt.runtime.collision, moma_rt.runtime.batch
    {extra}
    heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "matplotlib"))
    tools = sorted(m for m in sys.modules if m.startswith(("moma_rt.evaluation", "moma_rt.preview",
                                                           "moma_rt.figures", "moma_rt.export.")))
    print("heavy", heavy)
    print("tools", tools)
''')


def test_serving_imports_neither_torch_nor_matplotlib():
    # Not blocked: torch and matplotlib are installed here, so this fails if anything on the serving path
    # imports them (directly or through the tools). The CLI's parser is built too (its --help path).
    pytest.importorskip("matplotlib")
    proc = run([sys.executable, "-c", SERVING_IMPORT.format(extra="moma_rt.runtime.cli.parser()")])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "heavy []" in proc.stdout.splitlines(), proc.stdout
    assert "tools []" in proc.stdout.splitlines(), proc.stdout


def test_the_serving_import_check_sees_matplotlib():
    # The check above would see a heavy import: importing the preview tool's figures does load matplotlib.
    pytest.importorskip("matplotlib")
    proc = run([sys.executable, "-c", SERVING_IMPORT.format(extra="import moma_rt.figures as f; f.pyplot()")])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "matplotlib" in proc.stdout.splitlines()[0] and "moma_rt.figures" in proc.stdout.splitlines()[1]


def test_cli_demo_runs_without_torch(tiny_model, no_torch_env, tmp_path):
    out = tmp_path / "demo"
    code = textwrap.dedent(f'''
        import sys
        from moma_rt.runtime.cli import main
        rc = main(["--demo", "--model", {str(tiny_model)!r}, "--out", {str(out)!r}])
        bad = [m for m in sys.modules if m == "torch" or m.startswith("torch.")]
        assert not bad, bad
        sys.exit(rc)
    ''')
    proc = run([sys.executable, "-c", code], cwd=tmp_path, env=no_torch_env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "collisions: FIE" in proc.stdout
    assert {p.name for p in out.iterdir()} == {"demo_source.bvh", "demo_retargeted.glb", "demo_report.json"}


def test_console_script_runs_without_torch(tiny_model, no_torch_env, tmp_path):
    script = Path(sys.executable).parent / "moma-retarget"
    script = script if script.is_file() else shutil.which("moma-retarget")
    if not script:
        pytest.skip("the moma-retarget console script is not installed (pip install -e .)")
    proc = run([str(script), "--demo", "--no-optimize", "--model", str(tiny_model), "--out", str(tmp_path / "o")],
               cwd=tmp_path, env=no_torch_env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "o" / "demo_retargeted.glb").is_file()


# ---------------------------------------------------------------------------------------------------------
# Static check

def torch_imports(source: str) -> list[int]:
    """Lines of ``source`` that import torch (``import torch...``, ``from torch... import``, or
    ``importlib.import_module("torch...")`` / ``__import__("torch...")``)."""
    lines = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""] if node.level == 0 else []
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) and \
                isinstance(node.args[0].value, str) and (
                (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module") or
                (isinstance(node.func, ast.Name) and node.func.id in ("__import__", "import_module"))):
            names = [node.args[0].value]
        else:
            continue
        if any(n == "torch" or n.startswith("torch.") for n in names):
            lines.append(node.lineno)
    return lines


def test_the_static_check_finds_torch_imports():
    src = textwrap.dedent('''
        import numpy as np
        import torch
        from torch import nn
        import os, torch.nn.functional as F
        def f():
            import importlib
            return importlib.import_module("torch"), __import__("torch.onnx")
        from .torch_like import x
        import torchvision_not_torch
    ''')
    assert torch_imports(src) == [3, 4, 5, 8, 8]


def test_no_module_outside_export_imports_torch():
    files = sorted(p for p in PACKAGE_DIR.rglob("*.py") if "export" not in p.relative_to(PACKAGE_DIR).parts[:1])
    assert len(files) > 20 and any(p.parts[-2:] == ("runtime", "retargeter.py") for p in files)
    offenders = {str(p.relative_to(PACKAGE_DIR)): lines for p in files
                 if (lines := torch_imports(p.read_text(encoding="utf-8")))}
    assert not offenders, f"torch imported outside moma_rt/export: {offenders}"
    # And the export package does import it: the check looks at the right tree.
    assert torch_imports((PACKAGE_DIR / "export" / "train.py").read_text(encoding="utf-8"))


def test_runtime_imports_no_tools_and_no_export():
    """The serving package (``moma_rt/runtime``) stands alone: it never imports the evaluation, the preview,
    matplotlib helpers or the torch side, at module level or inside functions."""
    tools = ("evaluation", "preview", "figures", "export")
    offenders = {}
    for p in sorted((PACKAGE_DIR / "runtime").rglob("*.py")):
        rel = p.relative_to(PACKAGE_DIR)
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                if node.level == 0:
                    target = node.module or ""
                else:  # resolve the relative import against the module's package
                    base = list(("moma_rt",) + rel.parts[:-1])[: len(rel.parts) + 1 - node.level]
                    target = ".".join(base + ([node.module] if node.module else []))
                names = [target] + [f"{target}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            if any(n.split(".")[:2] in (["moma_rt", t] for t in tools) or n.split(".")[0] == "matplotlib"
                   for n in names):
                offenders.setdefault(str(rel), []).append(node.lineno)
    assert not offenders, f"the serving package imports tools: {offenders}"
