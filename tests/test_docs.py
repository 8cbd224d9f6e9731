"""The documentation keeps up with the code: every link between the README and docs/ lands on a
heading that exists, and every option of every ``vservo`` command is in docs/commands.md, in
that command's section."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from tests.conftest import REPO
from vservo.deploy.cli import build_parser

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]*?)(?:#([^)\s]+))?\)")


def _anchor(heading: str) -> str:
    """A heading's anchor as GitHub makes it: lower case, code and punctuation marks dropped
    (hyphens and underscores kept), spaces to hyphens."""
    text = heading.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    found: set[str] = set()
    fenced = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (m := re.match(r"#+ (.*)", line)):
            base, n = _anchor(m.group(1)), 1
            anchor = base
            while anchor in found:  # a repeated heading gets -1, -2, …
                anchor, n = f"{base}-{n}", n + 1
            found.add(anchor)
    return found


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_link_lands_on_a_file_and_a_heading_that_exist(doc: Path) -> None:
    broken = []
    text = re.sub(r"```.*?```", "", doc.read_text(encoding="utf-8"), flags=re.S)
    for target, anchor in LINK.findall(text):
        if target.startswith(("http://", "https://", "mailto:")):
            continue
        path = (doc.parent / target).resolve() if target else doc
        if not path.exists():
            broken.append(f"{target}: no such file")
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            broken.append(f"{target}#{anchor}: no such heading in {path.name}")
    assert not broken, "\n".join(broken)


def _commands(parser: argparse.ArgumentParser, name: str) -> dict[str, list[str]]:
    """Every command (``vservo bench loop``) and its options."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            out: dict[str, list[str]] = {}
            for sub, p in action.choices.items():
                out |= _commands(p, f"{name} {sub}")
            return out
    return {
        name: [
            o
            for a in parser._actions
            for o in a.option_strings
            if o.startswith("--") and o != "--help"
        ]
    }


def test_every_option_of_every_command_is_in_docs_commands() -> None:
    text = (REPO / "docs" / "commands.md").read_text(encoding="utf-8")
    sections = {
        m.group(1): m.group(2)
        for m in re.finditer(r"^### `(vservo[^`]*)`\n(.*?)(?=^### |\Z)", text, re.M | re.S)
    }
    missing = []
    for command, options in _commands(build_parser(), "vservo").items():
        section = next((s for title, s in sections.items() if title.startswith(command)), None)
        if section is None:
            missing.append(f"{command}: no section")
            continue
        missing += [f"{command} {o}" for o in options if f"`{o}" not in section]
    assert not missing, "\n".join(missing)
