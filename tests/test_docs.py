"""The README's headline table: one row a goal (figure, goal, met?, link), every link landing on
a heading that exists."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading: lower case, punctuation dropped, spaces as -."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    """The headings' anchors; a ``#`` line inside a fenced code block is a comment, not one."""
    found, fenced = set(), False
    for line in markdown.splitlines():
        fenced ^= line.startswith("```")
        if line.startswith("#") and not fenced:
            found.add(github_anchor(line.lstrip("#")))
    return found


def headline_rows(readme: str) -> list[list[str]]:
    section = readme.split("## Headline figures", 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("|")]
    return [[cell.strip() for cell in line.strip("|").split(" | ")] for line in lines[2:]]


def test_github_anchor_follows_githubs_rule():
    assert github_anchor(" The FPN frozen too, and the half minute (2026-12-23)") == \
        "the-fpn-frozen-too-and-the-half-minute-2026-12-23"
    assert github_anchor("Only the new rows: `learn.freeze: old_outputs`") == \
        "only-the-new-rows-learnfreeze-old_outputs"


def test_the_headline_table_has_one_row_a_goal_each_with_its_figure_goal_verdict_and_link():
    rows = headline_rows((ROOT / "README.md").read_text())
    assert len(rows) >= 10
    for row in rows:
        assert len(row) == 4, row
        figure, goal, met, link = row
        assert re.search(r"\d", figure) and goal, row
        assert len(figure) <= 200, f"a figure cell is a write-up, not a figure: {figure[:80]}..."
        assert re.fullmatch(r"yes|no|\d+ of \d+", met.strip("*")), f"met? is yes, no or N of M: {met}"


def test_every_headline_link_lands_on_an_existing_heading():
    readme = (ROOT / "README.md").read_text()
    for *_, link in headline_rows(readme):
        target = re.fullmatch(r"\[[^\]]+\]\(([^)#]*)(?:#([^)]*))?\)", link)
        assert target, f"not one link: {link}"
        path, anchor = target.groups()
        text = (ROOT / path).read_text() if path else readme
        if anchor:
            assert anchor in anchors(text), f"{path or 'README.md'} has no heading #{anchor}"


def relative_links(markdown: str) -> list[tuple[str, str]]:
    """(path, anchor) of every Markdown link that is not a URL, code spans left out."""
    text = re.sub(r"`[^`]*`", "", markdown)
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    return [tuple(link.partition("#")[::2]) for link in links if not re.match(r"[a-z]+:", link)]


def test_every_link_in_the_readme_and_the_docs_lands_on_a_file_and_heading_that_exist():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    broken = []
    for page in pages:
        for path, anchor in relative_links(page.read_text()):
            target = (page.parent / path).resolve() if path else page
            if not target.exists():
                broken.append(f"{page.relative_to(ROOT)}: {path} does not exist")
            elif anchor and target.suffix == ".md" and anchor not in anchors(target.read_text()):
                broken.append(f"{page.relative_to(ROOT)}: {path or page.name} has no heading #{anchor}")
    assert not broken, "\n".join(broken)


def test_no_committed_text_names_a_path_of_the_machine_it_was_made_on():
    """The checkout's own folder, its parent and the home folder are this machine's; the docs'
    commands name scratch folders relative to where they run, not /tmp."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True,
                           text=True).stdout.split("\0")
    machine = {str(ROOT.parent) + "/", str(Path.home()) + "/"} - {"//"}  # the checkout is inside the first
    found = []
    for name in filter(None, files):
        path = ROOT / name
        if path.suffix in {".jpg", ".png", ".pt"} or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        found += [f"{name}: {m}" for m in machine if m in text]
        if name.endswith(".md") and re.search(r"(^|[ `(=])/tmp/\w", text, re.M):
            found.append(f"{name}: a /tmp/ path")
    assert not found, "\n".join(found)
