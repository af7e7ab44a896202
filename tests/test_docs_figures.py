"""A figure that README.md and docs/*.md state in more than one place says the same everywhere.

The scheme (docs/contributing.md "Figures in the docs"): a figure stated in more than one place
carries a name, an HTML comment right before it that GitHub does not show,

    ... the whole of EgoDex is <!--fig:egodex.disk.jpeg-->~19 TB ...

and every occurrence of one name must give the same number and unit ("~", "about", "≈" and bold
aside). Names cannot catch a restatement nobody named, so the figures that are derived from the
same measurements in several documents, and so drift apart when one is updated (EgoDex's
"~10 TB" beside "~19 TB" for the same store), must be named wherever they appear: every figure
in TB, and every figure in MB per segment. Code (fences and inline spans) is left out.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

TAG = re.compile(r"<!--\s*fig:([a-z0-9_.]+)\s*-->")
HEDGE = r"(?:\*\*)?\s*(?:~|≈\s*|about\s+)?"  # what may sit between a name and its number
NUMBER = r"\d[\d,]*(?:\.\d+)?"
FIGURE = re.compile(rf"{HEDGE}({NUMBER})\s?([A-Za-z%]+)")  # the unit: "MB" of "MB/segment"
# Figures that must carry a name wherever they appear: corpus-scale totals and per-segment sizes.
MUST_NAME = re.compile(rf"({NUMBER})\s?(?:TB\b|MB(?:/| per )segment)")
NAMED_BEFORE = re.compile(rf"<!--\s*fig:[a-z0-9_.]+\s*-->\s*{HEDGE}$")


@dataclass(frozen=True)
class Figure:
    name: str
    value: str  # number and unit, e.g. "19 TB"
    where: str  # file:line

    def __str__(self) -> str:
        return f"{self.where}: {self.value}"


def prose(text: str) -> str:
    """The text with every fenced code block and inline code span blanked (commands, their
    output, an example of a name), line numbers kept."""
    text = re.sub(r"```.*?```", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.S)
    return re.sub(r"`[^`\n]+`", lambda m: " " * len(m.group(0)), text)


def _line(text: str, offset: int) -> int:
    return text.count("\n", 0, offset) + 1


def named_figures(name: str, text: str) -> tuple[list[Figure], list[str]]:
    """(the named figures of one document, the names misplaced or not followed by a figure)."""
    text = prose(text)
    found, malformed = [], []
    for tag in TAG.finditer(text):
        where = f"{name}:{_line(text, tag.start())}"
        if not text[text.rfind("\n", 0, tag.start()) + 1 : tag.start()].strip():
            # CommonMark: a line that starts with "<!--" opens a raw HTML block, which ends the
            # paragraph and shows the rest of the line unrendered.
            malformed.append(f"{where}: fig:{tag.group(1)} starts its line; put a word before it")
        figure = FIGURE.match(text, tag.end())
        if figure is None:
            malformed.append(f"{where}: fig:{tag.group(1)} is not followed by a number and its unit")
            continue
        number, unit = figure.group(1).replace(",", ""), figure.group(2)
        found.append(Figure(tag.group(1), f"{number} {unit}", where))
    return found, malformed


def unnamed_figures(name: str, text: str) -> list[str]:
    """The figures of one document that must carry a name (MUST_NAME) and carry none."""
    text = prose(text)
    return [
        f"{name}:{_line(text, m.start())}: {m.group(0)!r} has no <!--fig:NAME--> before it"
        for m in MUST_NAME.finditer(text)
        if not NAMED_BEFORE.search(text[max(0, m.start() - 120) : m.start()])
    ]


def disagreements(documents: dict[str, str]) -> list[str]:
    """Every problem of a set of documents ({name: Markdown text}): a name given two values, a
    name without a figure, a figure that must be named and is not."""
    by_name: dict[str, list[Figure]] = {}
    problems = []
    for name, text in documents.items():
        found, malformed = named_figures(name, text)
        problems += malformed + unnamed_figures(name, text)
        for figure in found:
            by_name.setdefault(figure.name, []).append(figure)
    for fig_name, figures in sorted(by_name.items()):
        if len({f.value for f in figures}) > 1:
            problems.append(f"fig:{fig_name} is stated with different values: " + "; ".join(map(str, figures)))
    return problems


def test_the_docs_state_each_figure_one_way():
    documents = {str(p.relative_to(REPO)): p.read_text() for p in DOCS}
    problems = disagreements(documents)
    assert not problems, "\n".join(problems)
    names = {f.name for text in documents.items() for f in named_figures(*text)[0]}
    assert "egodex.disk.jpeg" in names  # the scheme is in use, not silently matching nothing


def test_a_figure_named_twice_with_two_values_fails():
    """The disagreement this check is for: one store's size given as ~10 TB in one document and
    ~19 TB in another."""
    problems = disagreements(
        {
            "docs/a.md": "The whole of EgoDex is <!--fig:egodex.disk.jpeg-->~10 TB.",
            "docs/b.md": "| EgoDex | 913,559 | <!--fig:egodex.disk.jpeg-->**~19 TB** |",
        }
    )
    assert problems == ["fig:egodex.disk.jpeg is stated with different values: docs/a.md:1: 10 TB; docs/b.md:1: 19 TB"]


def test_the_same_value_twice_agrees_whatever_the_hedge():
    documents = {
        "a.md": "about <!--fig:x.size-->about 0.49 TB here",
        "b.md": "and\nit is <!--fig:x.size-->**~0.49 TB** there, <!--fig:y.size-->1,024 GB",
        "c.md": "| y | <!--fig:y.size-->1024 GB |",
    }
    assert disagreements(documents) == []


@pytest.mark.parametrize(
    "text",
    [
        "EgoDex would be ~10 TB in all.",
        "~11.3 MB per segment",
        "13.3 MB/segment",
        "| EgoDex | 12.2 TB |",
    ],
)
def test_an_unnamed_corpus_figure_fails(text):
    (problem,) = disagreements({"docs/a.md": f"Intro.\n{text}\n"})
    assert problem.startswith("docs/a.md:2: ") and "has no <!--fig:NAME-->" in problem


def test_a_name_may_not_start_a_line():
    (problem,) = disagreements({"a.md": "EgoDex is\n<!--fig:egodex.disk.jpeg-->~19 TB in all."})
    assert problem == "a.md:2: fig:egodex.disk.jpeg starts its line; put a word before it"


def test_figures_in_code_are_left_out_and_a_name_needs_a_figure():
    fence = "```bash\npython -m x  # 5 TB\n```\n"
    assert disagreements({"a.md": fence + "e.g. `<!--fig:z.total-->~9 TB`, `6 TB`\n"}) == []
    (problem,) = disagreements({"a.md": fence + "the <!--fig:z.total--> store"})
    assert problem == "a.md:4: fig:z.total is not followed by a number and its unit"


def test_no_document_embeds_a_file_git_does_not_track():
    """A fresh clone shows no broken image: every picture README.md and docs/*.md embed is a file
    in the repository (the README's demo picture is generated by `make demo-picture`, so it is
    named, not embedded)."""
    import subprocess

    tracked = set(
        subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    )
    broken = []
    for doc in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for target in re.findall(r"!\[[^\]]*\]\(([^)\s]+)", doc.read_text()):
            if "://" in target:  # a picture on the web is not the repository's to hold
                continue
            path = (doc.parent / target).resolve().relative_to(REPO).as_posix()
            if path not in tracked:
                broken.append(f"{doc.relative_to(REPO)}: embeds {target}, which git does not track")
    assert not broken, "\n".join(broken)
