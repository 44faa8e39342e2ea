"""The docs hold together: every relative link in README.md, CONTRIBUTING.md and
docs/**/*.md points at a file that exists, and every #anchor at a heading of its target
(GitHub's heading slugs); the README's minimal suite is a valid suite."""

from __future__ import annotations

import functools
import re
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parent.parent
LINK = re.compile(r"\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
FENCE = re.compile(r"^ {0,3}(```|~~~)")
EXTERNAL = ("http:", "https:", "mailto:")


def doc_files(root: Path = ROOT) -> list[Path]:
    return [p for p in (root / "README.md", root / "CONTRIBUTING.md") if p.is_file()] + sorted(
        (root / "docs").rglob("*.md"))


def _prose(text: str) -> list[str]:
    """The file's lines with fenced code blocks and inline code spans blanked (links there
    are not links), so line numbers stay the file's."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            out.append("")
        elif fenced:
            out.append("")
        else:
            out.append(re.sub(r"(`+)(?:(?!\1).)+?\1", lambda m: "x" * len(m.group(0)), line))
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: markup and punctuation dropped, lowercase, spaces to '-'."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text
    text = re.sub(r"<[^>]+>", "", text).lower()
    text = re.sub(r"[^\w\- ]", "", text)  # keeps letters, digits, '_', '-', spaces
    return text.replace(" ", "-")


@functools.lru_cache(maxsize=None)
def anchors(path: Path) -> frozenset[str]:
    """Every heading anchor of a markdown file; a repeated heading gets -1, -2, ... as on GitHub."""
    seen: dict[str, int] = {}
    out = set()
    for line in _outside_fences(path.read_text(encoding="utf-8")):
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return frozenset(out)


def _outside_fences(text: str) -> list[str]:
    """The lines outside fenced code blocks, inline code kept (a heading's slug reads it)."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            out.append(line)
    return out


def broken_links(path: Path) -> list[str]:
    """The relative links of a markdown file that do not resolve, as 'line: target (why)'."""
    bad = []
    for number, line in enumerate(_prose(path.read_text(encoding="utf-8")), 1):
        for target in LINK.findall(line):
            if target.startswith(EXTERNAL):
                continue
            file_part, _, anchor = target.partition("#")
            dest = (path.parent / unquote(file_part)).resolve() if file_part else path
            if not dest.exists():
                bad.append(f"{number}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and unquote(anchor).lower() not in anchors(dest):
                bad.append(f"{number}: {target} (no heading #{anchor} in {dest.name})")
    return bad


def test_the_checker_finds_broken_links(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n\n## A section: with `code`\n\n## Twice\n\n## Twice\n")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n"
        "[ok](other.md) [ok](other.md#a-section-with-code) [ok](#page) [ok](other.md#twice-1)\n"
        "[web](https://example.org/nothing) [mail](mailto:x@example.org)\n"
        "`[not a link](missing_in_code.md)`\n"
        "```\n[not a link](missing_in_fence.md)\n```\n"
        "[missing](missing.md) [bad anchor](other.md#no-such-section) [bad](#nowhere)\n"
    )
    assert broken_links(page) == [
        "9: missing.md (no such file)",
        "9: other.md#no-such-section (no heading #no-such-section in other.md)",
        "9: #nowhere (no heading #nowhere in page.md)",
    ]


def test_slugs_follow_github():
    assert slug("`Policy.predict` takes `skill=`") == "policypredict-takes-skill"
    assert slug("Why MSG trails the object frame on the insertion tasks") == \
        "why-msg-trails-the-object-frame-on-the-insertion-tasks"
    assert slug("The corrector's step factor") == "the-correctors-step-factor"
    assert slug("Tab. I: six tasks, three seeds") == "tab-i-six-tasks-three-seeds"


def test_every_relative_link_resolves():
    files = doc_files()
    assert ROOT / "README.md" in files and any(p.parent.name == "docs" for p in files)
    bad = {str(p.relative_to(ROOT)): broken_links(p) for p in files}
    assert not {k: v for k, v in bad.items() if v}


def test_design_has_the_sections_the_code_cites():
    # docstrings cite the design by section name ("docs/design.md, <section>"): each must be a heading
    cited = {"Numbers and priors", "Interfaces", "Frames and skills", "Batch first", "Composers",
             "Sample matching", "Weightings", "What composition samples", "Flow MCMC", "Speed", "Conventions",
             "Layout", "DESIGN notes"}
    assert {slug(s) for s in cited} <= anchors(ROOT / "docs" / "design.md")


def test_the_readme_minimal_suite_is_valid(tmp_path):
    from msgbench.suite import load_suite
    from msgbench.suite.plan import make_plan

    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"## A minimal suite\n+```yaml\n(.*?)```", readme, re.S)
    assert block, "README.md has no yaml block under 'A minimal suite'"
    path = tmp_path / "mine.yaml"
    path.write_text(block.group(1))
    suite = load_suite(path)
    assert suite.name == "mine" and len(make_plan(suite).cells) == 2
