"""The files vservo ships with: the scenarios (``deploy/scenarios/<name>.toml``), the stack
files, by name. The library (``shared.config``) loads whatever file it is given; this is the
one place that knows where the packaged ones live."""

from __future__ import annotations

from pathlib import Path

from vservo.shared.config import ConfigError, Scenario, StackConfig
from vservo.shared.config import load_scenario as load_scenario_file
from vservo.shared.config import load_stack as load_stack_file

HERE = Path(__file__).resolve().parent
SCENARIO_DIR = HERE / "scenarios"
STACK_FILE = HERE / "stack.toml"  # the default stack
REPLAY_STACK = HERE / "replay-stack.toml"  # replay in place of the simulator and the camera
STACK_DIR = HERE / "stacks"  # stacks of one host's share, by name
PROFILES = HERE / "zenoh"  # the Zenoh profiles, by name (multihost, secure)
TEMPLATE_DIR = HERE / "templates"  # scenarios of real robots, to copy (``vservo init``)


def scenario_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def template_names() -> list[str]:
    return sorted(p.stem for p in TEMPLATE_DIR.glob("*.toml"))


def scenario_file(name_or_path: str | Path) -> Path:
    """The scenario file of a packaged scenario's name (``paper-exp1``), or a path to a TOML
    file as it is (absolute). Raises ``ConfigError`` for an unknown name."""
    text = str(name_or_path)
    p = Path(text)
    if p.suffix == ".toml" or "/" in text:
        return p.resolve()
    path = SCENARIO_DIR / f"{text}.toml"
    if not path.exists():
        raise ConfigError(f"{path}: no such scenario (known: {', '.join(scenario_names())})")
    return path


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A scenario by name or path, validated; raises ``ConfigError``."""
    return load_scenario_file(scenario_file(name_or_path))


def load_stack(path: str | Path | None = None) -> StackConfig:
    """A stack file, the default one when ``path`` is None, or a packaged one by name
    (``deploy/stacks/<name>.toml``: ``robot-host``, ``vision-host``, ``ros2-robot``); raises
    ``ConfigError``."""
    if path is None:
        return load_stack_file(STACK_FILE)
    packaged = STACK_DIR / f"{path}.toml"
    return load_stack_file(packaged if not Path(path).exists() and packaged.exists() else path)
