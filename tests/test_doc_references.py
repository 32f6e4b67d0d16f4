"""The documents the code cites are in the repository: every ``docs/*.md`` a module, test, benchmark or doc
page names exists, and nothing cites the design notes outside the repository (``DESIGN.md``)."""

from __future__ import annotations

import re

from moma_rt.paths import REPO_ROOT

DOC_REF = re.compile(r"docs/([\w./-]+?\.(?:md|png))")


def _sources():
    for folder, pattern in (("moma_rt", "*.py"), ("tests", "*.py"), ("benchmarks", "*.py"), ("docs", "*.md"),
                            ("benchmarks", "*.md")):
        yield from sorted((REPO_ROOT / folder).rglob(pattern))
    yield REPO_ROOT / "README.md"


def test_cited_docs_exist_and_design_is_in_the_repository():
    assert (REPO_ROOT / "docs" / "design.md").is_file()
    missing, outside = {}, []
    for path in _sources():
        text = path.read_text(encoding="utf-8")
        rel = str(path.relative_to(REPO_ROOT))
        if "DESIGN.md" in text and path.name != "test_doc_references.py":
            outside.append(rel)
        for name in DOC_REF.findall(text):
            if not (REPO_ROOT / "docs" / name).is_file():
                missing.setdefault(rel, []).append(name)
    assert not outside, f"these cite DESIGN.md, which is not in the repository (use docs/design.md): {outside}"
    assert not missing, f"cited docs that do not exist: {missing}"


def test_architecture_names_every_module_and_command():
    import tomllib

    from moma_rt.paths import PACKAGE_DIR

    text = (REPO_ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    modules = [p for p in PACKAGE_DIR.rglob("*.py") if p.name != "__init__.py"]
    assert len(modules) > 60
    unnamed = sorted(str(p.relative_to(PACKAGE_DIR)) for p in modules if f"{p.name}`" not in text
                     and f"{p.name} " not in text and f"{p.name}," not in text and f"{p.name})" not in text)
    assert not unnamed, f"docs/architecture.md does not name these modules: {unnamed}"
    scripts = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"]
    # moma-rt's subcommands, as moma_rt/cli.py dispatches them.
    sub = re.findall(r'"(\w+)": _\w+', (PACKAGE_DIR / "cli.py").read_text(encoding="utf-8"))
    assert set(sub) >= {"map", "clips", "info", "preview"}
    commands = sorted(scripts) + [f"moma-rt {c}" for c in sub]
    assert not [c for c in commands if f"`{c}" not in text], "docs/architecture.md lacks a command"
