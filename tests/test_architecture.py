"""The structure the code promises, checked from its source: layers import downwards only and
never in a circle, one module per outside library, services stay thin, loops wait on events,
and the data flow in docs/architecture.md is the one the services use."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO
from vservo.shared.topology import FLOW

PACKAGES = ("shared", "services", "deploy")
# What each part of the library may import from the rest of it (besides itself).
ALLOWED = {
    "shared.keys": set(),
    "shared.codec": set(),
    "shared.messages": {"shared.codec"},
    "shared.config": {"shared.keys", "shared.messages"},
    "shared.geometry": {"shared.config"},
    "shared.topology": {"shared.keys", "shared.messages"},
    "shared.bus": {"shared.keys", "shared.messages"},
    "shared.runtime": {"shared.bus", "shared.config", "shared.messages", "shared.topology"},
    "shared.vision": {"shared.config", "shared.geometry"},
    "shared.control": {"shared.config", "shared.geometry"},
    "shared.sim": {"shared.config", "shared.geometry"},
    "shared.devices": {"shared.config"},
    "shared.recording": {"shared.codec", "shared.config", "shared.geometry", "shared.messages"},
    "shared.ros2": {
        "shared.bus",
        "shared.config",
        "shared.geometry",
        "shared.keys",
        "shared.messages",
    },
}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            parts = path.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


MODULES = _modules()


def _imported(path: Path) -> set[str]:
    """Every module a file imports, at any depth of its code (``from pkg import mod`` counts
    as ``pkg.mod``, not as the package)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub.removeprefix("vservo.") in MODULES else node.module)
    return found


def _imports(path: Path) -> set[str]:
    """The project modules a file imports, named by their folder in the repository
    (``vservo.shared.keys`` → ``shared.keys``)."""
    named = {m.removeprefix("vservo.") for m in _imported(path) if m.startswith("vservo.")}
    return {m for m in named if m.split(".")[0] in PACKAGES}


GRAPH = {
    name: {m for m in _imports(path) if m in MODULES and m != name}
    for name, path in MODULES.items()
}


def _part(module: str) -> str:
    """``shared.vision.surf`` → ``shared.vision``; ``services.camera.__main__`` → services."""
    parts = module.split(".")
    if parts[0] == "shared" and len(parts) > 1:
        return ".".join(parts[:2])
    return parts[0]


def _layer(module: str) -> int:
    """shared < services < deploy < deploy.bench (benches use the deployment as a user
    would) < deploy.cli (the command that offers it all)."""
    if module.startswith("deploy.cli"):
        return 4
    if module.startswith("deploy.bench"):
        return 3
    return {"shared": 0, "services": 1, "deploy": 2}[module.split(".")[0]]


def test_the_code_is_imported_by_its_installed_name_only() -> None:
    """``vservo.shared``, never ``shared``: the repository's folders are installed as parts of
    the one package ``vservo``, and a bare name would load a second copy of a module (or none,
    outside the repository)."""
    bare = sorted(
        f"{path.relative_to(REPO)} imports {m}"
        for path in [*MODULES.values(), *(REPO / "tests").rglob("*.py")]
        for m in _imported(path)
        if m.split(".")[0] in PACKAGES
    )
    assert not bare, "\n".join(bare)


def test_layers_import_downwards_only() -> None:
    """Each layer imports only the ones below it; inside shared, each part only the parts
    it is allowed."""
    wrong = []
    for name, deps in GRAPH.items():
        for dep in deps:
            if _layer(dep) > _layer(name):
                wrong.append(f"{name} imports {dep}")
            elif name.startswith("shared.") and _part(dep) != _part(name):
                if _part(dep) not in ALLOWED.get(_part(name), set()):
                    wrong.append(f"{name} imports {dep}")
    assert not wrong, "\n".join(sorted(wrong))


def test_no_import_circle() -> None:
    seen: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(name: str, path: list[str]) -> list[str] | None:
        seen[name] = 1
        for dep in sorted(GRAPH[name]):
            if seen.get(dep) == 1:
                return [*path, name, dep]
            if dep not in seen and (cycle := visit(dep, [*path, name])):
                return cycle
        seen[name] = 2
        return None

    for name in sorted(GRAPH):
        if name not in seen:
            cycle = visit(name, [])
            assert cycle is None, " → ".join(cycle)


@pytest.mark.parametrize(
    ("library", "home"), [("zenoh", "shared.bus"), ("rerun", "shared.recording")]
)
def test_one_module_speaks_to_each_outside_system(library: str, home: str) -> None:
    users = []
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            if any(n.split(".")[0] == library for n in names):
                users.append(name)
    assert {u for u in users if not u.startswith(home)} == set(), users


@pytest.mark.parametrize("service", sorted(FLOW))
def test_services_are_thin(service: str) -> None:
    """A service translates between messages and library calls: no more than a screen."""
    lines = (REPO / "services" / service / "__main__.py").read_text().count("\n")
    assert lines <= 90, f"services/{service} has {lines} lines"


def test_no_sleep_stands_in_for_an_event_in_services_or_deploy() -> None:
    """Loops wait on their input (``Service.each``, an inbox, a condition). The one sleep
    left retries a TCP connection to a viewer that gives no other sign of listening."""
    allowed = {"deploy/view.py": 1}
    found = {}
    for pkg in ("services", "deploy"):
        for path in (REPO / pkg).rglob("*.py"):
            n = len(re.findall(r"\btime\.sleep\(", path.read_text(encoding="utf-8")))
            if n:
                found[str(path.relative_to(REPO))] = n
    assert found == allowed


def test_the_documented_data_flow_is_the_one_services_use() -> None:
    """docs/architecture.md's table lists, per service, what it subscribes to and publishes;
    it must say what shared/topology.py (which the services subscribe through) says."""
    text = (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")
    section = text.split("## The data flow", 1)[1].split("\n## ", 1)[0]
    rows = [line.strip("|").split("|") for line in section.splitlines() if line.startswith("| `")]

    def names(cell: str) -> tuple[str, ...]:
        return tuple(re.findall(r"`(\w+)`", cell))

    documented = {names(s)[0]: (names(i), names(o), names(q)) for s, i, o, q in rows}
    assert documented == {s: (f.inputs, f.outputs, f.serves) for s, f in FLOW.items()}


def test_a_command_line_imports_only_its_own_commands_module() -> None:
    """`vservo run`, `status` and `up` start without the recorder's viewer library, the
    compiled kernels or the benches: each `vservo …` a test or a user starts pays for what
    its command uses only."""
    heavy = (
        "rerun",
        "numba",
        "vservo.deploy.bench",
        "vservo.deploy.export",
        "vservo.shared.recording",
    )
    code = (
        "import sys\n"
        "from vservo.deploy import cli\n"
        "for command in cli.OWN_COMMANDS:\n"
        "    cli.build_parser(command).parse_args([command])\n"
        f"print(sorted(m for m in {heavy!r} if m in sys.modules))\n"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.strip()
    assert loaded == "[]", loaded
    full = subprocess.run(
        [sys.executable, "-m", "vservo.deploy.cli", "bench", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert full.returncode == 0 and "campaign" in full.stdout, full.stdout + full.stderr
