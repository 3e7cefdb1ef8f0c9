"""The manual keeps its promises: every command that README.md and docs/ show parses with the flags it
shows, every ``make`` target it names exists, every relative link and anchor resolves, the README stays a
manual (at most 300 lines), and no page names an issue number."""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
from pathlib import Path

import pytest

from handover import cli

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```([a-z]*)\n(.*?)^```", re.S | re.M)
SHELL = ("sh", "bash", "shell", "console")
"""The fences whose lines are commands (``text`` blocks hold output)."""
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def _blocks(text: str) -> list[str]:
    return [body for _, body in FENCE.findall(text)]


def _commands(page: Path, program: str) -> list[tuple[int, list[str]]]:
    """Each line of ``page``'s code blocks that runs ``program`` (``handover``, ``.venv/bin/handover``,
    ``make``), without its comment, split as a shell would: (line number, argv after the program)."""
    text = page.read_text()
    found = []
    for m in FENCE.finditer(text):
        if m.group(1) not in SHELL:
            continue
        first_line = text.count("\n", 0, m.start(2)) + 1
        block = m.group(2).replace("\\\n", " \n")  # a continued line is one command, on its first line
        for i, line in enumerate(block.splitlines()):
            line = line.strip()
            if line.startswith("$ "):
                line = line[2:]
            words = shlex.split(line, comments=True) if line and not line.startswith("#") else []
            command: list[str] = []
            for word in [*words, "&"]:  # a line may run several, joined by & ; && |
                if word not in ("&", ";", "&&", "|", "||"):
                    command.append(word)
                    continue
                if command and command[0].split("/")[-1] == program:
                    found.append((first_line + i, command[1:]))
                command = []
    return found


def _parser() -> argparse.ArgumentParser:
    """``handover``'s parser with every subcommand's arguments (``cli.main`` adds only the chosen one's)."""
    parser, sub = cli.build_parser()
    for name, (module_name, help_text) in cli.COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        importlib.import_module(f"handover.commands.{module_name}").add_arguments(p)
    return parser


HANDOVER_LINES = [(page, n, argv) for page in PAGES for n, argv in _commands(page, "handover")]


def test_the_pages_show_commands_at_all():
    """The collection below is not empty by accident: the README's two commands and its tour are found."""
    readme = [argv for page, _, argv in HANDOVER_LINES if page.name == "README.md"]
    assert len(readme) >= 10
    assert {argv[0] for argv in readme} >= {"simulate", "up", "report", "design", "status"}
    assert [argv for _, argv in _commands(ROOT / "README.md", "make")][:2] == [["run"], ["test"]]


@pytest.mark.parametrize(
    ("page", "line", "argv"),
    HANDOVER_LINES,
    ids=[f"{p.relative_to(ROOT)}:{n}" for p, n, _ in HANDOVER_LINES],
)
def test_every_command_shown_parses(page, line, argv, capsys):
    """``handover ARGV`` as a page shows it is accepted by the command's own parser (a renamed flag, a
    removed subcommand or a wrong choice fails here), and ``handover SUBCOMMAND --help`` prints its help."""
    parser = _parser()
    try:
        parser.parse_args(argv)
    except SystemExit:  # argparse exits 2 with its message on stderr
        pytest.fail(f"{page.relative_to(ROOT)}:{line}: handover {shlex.join(argv)}: {capsys.readouterr().err}")
    with pytest.raises(SystemExit) as done:
        parser.parse_args([argv[0], "--help"])
    assert done.value.code == 0
    assert f"usage: handover {argv[0]}" in capsys.readouterr().out


def test_every_make_target_shown_exists():
    makefile = (ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([a-zA-Z][\w-]*):", makefile, re.M))
    shown = {argv[0] for page in PAGES for _, argv in _commands(page, "make") if argv}
    assert shown, "no make command found in the pages"
    assert shown <= targets, f"make targets shown but not in the Makefile: {sorted(shown - targets)}"


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, markup and punctuation other than ``-`` and ``_`` dropped,
    each space a ``-``."""
    text = re.sub(r"[`*]|\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text = FENCE.sub("", page.read_text())
    seen: dict[str, int] = {}
    anchors = set()
    for heading in re.findall(r"^#{1,6} (.+)$", text, re.M):
        slug = _slug(heading)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def test_the_slug_is_githubs():
    assert _slug("`handover up --secure`") == "handover-up---secure"
    assert _slug("The distributed rig: three services over Zenoh") == "the-distributed-rig-three-services-over-zenoh"


def test_every_relative_link_resolves():
    """Every relative link or image of README.md and docs/ names a file of the checkout and, with ``#``,
    one of that page's headings."""
    broken = []
    for page in PAGES:
        for m in LINK.finditer(FENCE.sub("", page.read_text())):
            target = m.group(1) or m.group(2)
            if re.match(r"[a-z]+:", target):  # https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            if not file.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)


def test_the_readme_is_a_manual_of_at_most_300_lines():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 300, len(lines)
    assert lines[0].startswith("# ")
    first = _blocks((ROOT / "README.md").read_text())[0].splitlines()
    assert [line.split()[:2] for line in first[:2]] == [["make", "run"], ["make", "test"]]


def test_no_page_names_an_issue_number():
    named = [
        f"{page.relative_to(ROOT)}:{n}: {line.strip()}"
        for page in PAGES
        for n, line in enumerate(page.read_text().splitlines(), 1)
        if re.search(r"\bissues? #?\d+", line, re.I)
    ]
    assert not named, "\n".join(named)
