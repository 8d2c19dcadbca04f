"""The README's Quickstart (exactly two commands, the ones CI and users run), the faults
table in docs/operations.md, and the README and docs pages' relative links."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def block_after(text: str, marker: str) -> list[str]:
    match = re.search(rf"<!-- {marker} -->\s*```\n(.*?)```", text, re.S)
    assert match, f"no code block under <!-- {marker} -->"
    return [line for line in match.group(1).splitlines() if line.strip()]


def test_quickstart_has_the_two_commands():
    text = (ROOT / "README.md").read_text()
    quickstart = text.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    assert quickstart.count("```") == 4  # two code blocks, nothing else to run
    run, test = block_after(text, "run-command"), block_after(text, "test-command")
    assert len(run) == 1 and len(test) == 1
    assert run[0].endswith("-m aec_dist.launch") and "pip install -e ." in run[0]
    assert test[0].endswith('-m pytest -m "not slow"') and 'pip install -e ".[test]"' in test[0]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "<!-- test-command -->" in ci and "pytest -m slow" in ci  # CI runs exactly this block, then the slow ones


def test_every_fault_in_the_matrix_names_a_test_that_exists():
    text = (ROOT / "docs" / "operations.md").read_text()
    table = text.split("**Faults.**", 1)[1].split("\n\n", 2)[1]
    rows = [line for line in table.splitlines() if line.startswith("| ") and "`" in line.rsplit("|", 2)[1]]
    assert len(rows) >= 12
    for row in rows:
        named = re.findall(r"`([\w/]+\.py)(?:::(\w+))?`", row.rsplit("|", 2)[1])
        assert named, row
        for module, name in named:
            source = (ROOT / "tests" / module).read_text()
            assert name is None or name == "" or f"def {name}(" in source, (module, name)


def test_the_readme_is_short():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 200


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
    return {slug(m) for m in re.findall(r"^#+ (.+)$", text, re.M)}


def test_every_relative_link_resolves():
    assert (ROOT / "docs" / "performance.md") in PAGES
    broken = []
    for page in PAGES:
        text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)  # not in code blocks
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z][a-z0-9+.-]*:", target):
                continue  # http(s), mailto:
            path, _, anchor = target.partition("#")
            resolved = (page.parent / path).resolve() if path else page  # "#x": a heading of this page
            if not resolved.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)
