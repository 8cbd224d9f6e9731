"""vservo's pytest plugin (entry point ``pytest11``): ``pytest --vservo-baselines PATH`` turns
every recording under PATH (files, or folders searched for ``*.rrd``) into one test item,
``<recording>::replay``, that replays it through today's pipeline as ``vservo replay --check``
does (on a loopback network of its own) and fails with the first deviating frame and signal.
``--vservo-tolerance SIGNAL=VALUE`` sets a tolerance as ``--tolerance`` does.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from vservo.deploy.replay import CheckResult

# vservo itself is imported only when baselines are asked for: pytest loads this plugin in
# every run in an environment where vservo is installed, and importing the replay (Zenoh,
# rerun, OpenCV) costs about a second.

ITEM = "replay"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("vservo", "vservo replay baselines")
    group.addoption(
        "--vservo-baselines",
        action="append",
        default=[],
        metavar="PATH",
        help="recordings (files or folders of .rrd) to replay as regression tests",
    )
    group.addoption(
        "--vservo-tolerance",
        action="append",
        default=[],
        metavar="SIGNAL=VALUE",
        help="a signal's tolerance, as vservo replay --tolerance",
    )


class BaselineFailure(Exception):
    """A baseline that did not replay within tolerance (or could not be checked)."""

    def __init__(self, result: CheckResult) -> None:
        super().__init__(result.failure_text())
        self.result = result


class BaselineItem(pytest.Item):
    """One recording, replayed and checked."""

    def __init__(self, *, recording: Path, tolerances: list[str], **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.recording = recording
        self.tolerances = tolerances

    def runtest(self) -> None:
        from vservo.deploy.processes import free_endpoint
        from vservo.deploy.replay import CheckResult

        with tempfile.TemporaryDirectory(prefix="vservo-baseline-") as tmp:
            out = Path(tmp) / "check.json"
            cmd = [sys.executable, "-m", "vservo.deploy.cli", "replay", str(self.recording)]
            cmd += ["--check", "--json", str(out), "--endpoint", free_endpoint()]
            cmd += ["--robot", f"baseline{os.getpid()}x{abs(hash(self.nodeid)) % 10**6}"]
            for item in self.tolerances:
                cmd += ["--tolerance", item]
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            try:
                data = json.loads(out.read_text())["recordings"][0]
                result = CheckResult.from_json(data)
            except (OSError, ValueError, KeyError, IndexError, TypeError):
                tail = (proc.stdout + proc.stderr).strip().splitlines()[-5:]
                raise BaselineFailure(
                    CheckResult(str(self.recording), "error", " | ".join(tail))
                ) from None
        if result.exit_code != 0:
            raise BaselineFailure(result)

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException], style: Any = None) -> str:
        if not isinstance(excinfo.value, BaselineFailure):
            return str(super().repr_failure(excinfo))
        r = excinfo.value.result
        lines = [f"{r.result}: {r.failure_text()}"]
        for name, s in r.signals.items():
            mark = "ok" if s.ok else f"out of tolerance from frame {s.first_out}"
            lines.append(
                f"  {name:<20} max |Δ| {s.max_abs_deviation:.3g} at frame {s.at_frame} "
                f"(tolerance {s.tolerance:g}): {mark}"
            )
        return "\n".join(lines)

    def reportinfo(self) -> tuple[Path, int | None, str]:
        return self.path, None, f"vservo baseline {self.recording.name}"


class BaselineFile(pytest.File):
    """A recording given to ``--vservo-baselines``: one item."""

    def collect(self) -> Iterator[BaselineItem]:
        tolerances = list(self.config.getoption("vservo_tolerance"))
        yield BaselineItem.from_parent(self, name=ITEM, recording=self.path, tolerances=tolerances)


@pytest.hookimpl(tryfirst=True)  # before -k and -m deselect
def pytest_collection_modifyitems(
    session: pytest.Session, config: pytest.Config, items: list[pytest.Item]
) -> None:
    paths = config.getoption("vservo_baselines")
    if not paths:
        return
    from vservo.deploy.replay import recordings_in
    from vservo.shared.recording.compare import parse_tolerances

    try:
        files = recordings_in(paths)
        parse_tolerances(config.getoption("vservo_tolerance"))
    except ValueError as exc:
        raise pytest.UsageError(f"--vservo-baselines: {exc}") from None
    for f in files:
        node = BaselineFile.from_parent(session, path=f.resolve())
        found = list(node.collect())
        # counted as collected, as a file pytest found itself is
        config.hook.pytest_collectreport(
            report=pytest.CollectReport(node.nodeid, "passed", None, list(found))
        )
        items.extend(found)
