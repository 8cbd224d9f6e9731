"""Fuzzing over Zenoh: a session joins a running ``vservo run`` and publishes thousands of
malformed messages on every key a service subscribes to — random bytes, truncated msgpack,
unknown schema or version, wrong shapes, NaN/Inf, absurd sizes. No service may crash or
restart, each must count exactly what it refused (as ``vservo status`` shows), and the run
must still converge."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections import Counter
from functools import partial
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from tests.conftest import REPO, free_port, vservo, wait_for
from tests.conftest import VALID_MESSAGES as VALID
from vservo.deploy.status import query_status
from vservo.shared.bus import Bus, BusConfig
from vservo.shared.keys import SERVICES, Keys
from vservo.shared.messages import (
    MAX_PAYLOAD_BYTES,
    Command,
    Episode,
    Image,
    Matches,
    Message,
    PreflightReport,
    ServoError,
    ServoRequest,
    State,
    Status,
)

PER_KEY = 1000  # malformed messages on each key
KINDS = ("random-bytes", "truncated", "schema", "version", "shape", "nan-inf", "absurd-size")


def malformed(cls: type[Message], kind: str, rng: np.random.Generator) -> bytes:
    """One payload of ``kind`` that no decoder of ``cls`` may accept."""
    good = VALID[cls].encode()
    body: dict[str, Any] = msgpack.unpackb(good, raw=False)
    arrays = [k for k, v in body.items() if isinstance(v, dict) and "shape" in v]
    if kind == "random-bytes":
        return rng.bytes(int(rng.integers(0, 300)))
    if kind == "truncated":
        return good[: int(rng.integers(0, len(good)))]
    if kind == "schema":
        body["schema"] = rng.choice(
            ["vservo.nope", "", "vservo.state" if cls is not State else "x"]
        )
    elif kind == "version":
        body["v"] = int(rng.choice([0, 2, 99, -1]))
    elif kind == "shape" and arrays:
        name = str(rng.choice(arrays))
        body[name] = {**body[name], "shape": [*body[name]["shape"], 1, 2]}
    elif kind == "shape" and (maps := [k for k, v in body.items() if isinstance(v, dict)]):
        body[maps[0]] = {"published": [0.5]}  # no arrays: a map's value of no kind
    elif kind == "shape":  # no arrays, no maps (a servo request): a name that is a number
        body[next(k for k, v in body.items() if isinstance(v, str) and k != "schema")] = 5
    elif kind == "nan-inf":
        body["stamp"] = float(rng.choice([np.nan, np.inf, -np.inf]))
    elif kind == "absurd-size" and arrays:
        name = str(rng.choice(arrays))
        body[name] = {**body[name], "shape": [2**31] * len(body[name]["shape"])}
    elif "service" in body:  # absurd-size without arrays: a 10 kB name
        body["service"] = "x" * 10_000
    elif "args" in body:  # …or command line
        body["args"] = {"camera": "x" * 10_000}
    else:  # …or any text
        body[next(k for k, v in body.items() if isinstance(v, str) and k != "schema")] = (
            "x" * 10_000
        )
    return msgpack.packb(body, use_bin_type=True)


_vservo = partial(vservo, timeout=60.0)


def _rejected(endpoint: str, robot: str) -> dict[str, dict[str, int]] | None:
    s = query_status(robot, endpoint, timeout=3.0)
    return {r["name"]: r["rejected"] for r in s["services"]} if s else None


@pytest.mark.slow
def test_every_malformed_message_is_refused_and_counted_during_a_run(tmp_path: Path) -> None:
    for cls in VALID:  # the generator itself: every kind refused by the decoder
        for kind in KINDS:
            with pytest.raises(ValueError):
                cls.decode(malformed(cls, kind, np.random.default_rng(0)))
    endpoint, robot = f"tcp/127.0.0.1:{free_port()}", "fuzzed"
    keys = Keys(robot)
    out = tmp_path / "run.json"
    run = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vservo.deploy.cli",
            "run",
            "--endpoint",
            endpoint,
            "--robot",
            robot,
            "--record",
            str(tmp_path / "run.rrd"),
            "--json",
            str(out),
            "--max-iterations",
            "2000",
            "--set",
            "control.gain=0.1",
            "--set",
            'control.gain_mode="constant"',
        ],
        # a slow approach (about 440 iterations): the fuzzing happens mid-run
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(run.stdout or []), daemon=True)
    reader.start()
    # key published on → (message class, {service: key its counter is under})
    targets: dict[str, tuple[type[Message], dict[str, str]]] = {
        keys.state: (State, {"camera": keys.state, "recorder": keys.state}),
        keys.image: (Image, {"features": keys.image, "recorder": keys.image}),
        keys.matches: (Matches, {"controller": keys.matches, "recorder": keys.matches}),
        keys.servo_error: (ServoError, {"recorder": keys.servo_error}),
        keys.command: (Command, {"simulator": keys.command, "recorder": keys.command}),
        keys.status("fuzzer"): (Status, {"recorder": keys.status_all}),
        keys.episodes: (Episode, {name: keys.episodes for name in SERVICES}),
        keys.servo_request: (ServoRequest, {"controller": keys.servo_request}),
        keys.preflight: (PreflightReport, {"recorder": keys.preflight}),
    }
    try:
        assert wait_for(
            lambda: (
                (s := query_status(robot, endpoint, timeout=2.0))
                and all(r["state"] == "ready" for r in s["services"])
            ),
            120.0,
            interval=0.5,
        ), "".join(lines)
        with Bus(BusConfig(robot=robot, connect=(endpoint,))) as bus:
            pubs = {key: bus.publisher(key) for key in targets}  # all BLOCK: none dropped
            probe = b"\xc1"  # never valid msgpack

            # One probe per key first: through the hub nothing sent by a joined session is
            # lost, so each service counts exactly one, and once that is reported every
            # earlier message has been handled (one session, one key: in order).
            for pub in pubs.values():
                pub.put_bytes(probe)
            probes = {(svc, c): 1 for _, where in targets.values() for svc, c in where.items()}

            def reached(want: dict[tuple[str, str], int]) -> dict[str, dict[str, int]] | None:
                seen = _rejected(endpoint, robot) or {}
                done = all(seen.get(s, {}).get(c, 0) >= n for (s, c), n in want.items())
                return seen if done else None

            before = wait_for(lambda: reached(probes), 30.0, interval=0.5)
            assert before, f"a probe was lost: {_rejected(endpoint, robot)}; " + "".join(lines)
            for (svc, key), n in probes.items():
                assert before[svc][key] == n, (svc, key, before[svc][key])
            rng = np.random.default_rng(7)
            sent: Counter[str] = Counter()
            for key, (cls, _) in targets.items():
                for k in range(PER_KEY):
                    pubs[key].put_bytes(malformed(cls, KINDS[k % len(KINDS)], rng))
                    sent[key] += 1
                pubs[key].put_bytes(b"\0" * (MAX_PAYLOAD_BYTES + 1))  # too large to decode
                sent[key] += 1
            expected = {
                (svc, counted): before.get(svc, {}).get(counted, 0) + sent[key]
                for key, (_, where) in targets.items()
                for svc, counted in where.items()
            }

            after = wait_for(lambda: reached(expected), 60.0, interval=1.0)
            got = _rejected(endpoint, robot)
            assert after, f"expected {expected}, counted {got}"
            for (svc, key), n in expected.items():
                assert after[svc][key] == n, (svc, key, after[svc][key], n)
        human = _vservo("status", "--robot", robot, "--endpoint", endpoint)
        assert human.returncode == 0, human.stderr
        ctl = next(line for line in human.stdout.splitlines() if line.startswith("controller"))
        assert f"matches {expected[('controller', keys.matches)]}" in ctl, human.stdout
        code = run.wait(timeout=300)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    reader.join(timeout=5)
    told = "".join(lines)
    assert code == 0, told
    summary = json.loads(out.read_text())
    assert summary["converged"], told
    assert summary["restarts"] == {n: 0 for n in SERVICES}, told
