"""``vservo view RUN.rrd [--web]``, ``vservo view BASE.rrd OTHER.rrd`` (two runs side by side on
one frame timeline, with their deviations: ``shared.recording.sidebyside``) and the live
viewer behind ``vservo run|up --view``.

The viewer is the ``rerun`` executable of the environment. Its servers bind to 127.0.0.1
only, and rerun's usage analytics are switched off (``rerun analytics disable``, a setting
of the user's rerun configuration) before any viewer starts.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.parse
from pathlib import Path
from typing import Any

from vservo.deploy.processes import terminate
from vservo.shared.recording import RecordingError, read_run, rrd_version, segments
from vservo.shared.recording.sidebyside import write_side_by_side

DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876


def rerun_executable() -> str:
    """The viewer binary shipped with rerun-sdk (``rerun_cli/rerun``), run directly rather
    than through its Python wrapper so that stopping it stops the viewer; else ``rerun`` on
    PATH."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).parent / "rerun"
        if binary.exists():
            return str(binary)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if not found:
        raise SystemExit("vservo: the rerun viewer is not installed (pip install rerun-sdk)")
    return found


def disable_analytics(rerun: str) -> None:
    subprocess.run(
        [rerun, "analytics", "disable"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=30,
        check=False,
    )


def web_url(web_port: int, grpc_port: int) -> str:
    """The page of the web viewer, pointed at the gRPC server that holds the data."""
    source = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(source, safe='')}"


def grpc_url(grpc_port: int) -> str:
    """Where a recorder streams to a viewer started by ``start_viewer``."""
    return f"rerun+http://127.0.0.1:{grpc_port}/proxy"


def viewer_command(files: list[Path], *, web: bool, web_port: int, grpc_port: int) -> list[str]:
    rerun = rerun_executable()
    cmd = [rerun, "--bind", "127.0.0.1", "--port", str(grpc_port)]
    if web:
        cmd += ["--serve-web", "--web-viewer-port", str(web_port)]
    return cmd + [str(f) for f in files]


def start_viewer(
    files: list[Path],
    *,
    web: bool,
    web_port: int = DEFAULT_WEB_PORT,
    grpc_port: int = DEFAULT_GRPC_PORT,
    outlive: bool = False,
) -> subprocess.Popen[bytes]:
    """Start a viewer (native, or web server with ``web``) on ``files``, or empty to
    receive a live stream at ``grpc_url(grpc_port)``. ``outlive``: in a session of its own,
    so that it stays when the run ends or is interrupted; otherwise ``vservo view`` stops it
    when it is stopped (Ctrl-C or SIGTERM)."""
    disable_analytics(rerun_executable())
    if not web and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise SystemExit("vservo: no display for the native viewer; use --web")
    return subprocess.Popen(
        viewer_command(files, web=web, web_port=web_port, grpc_port=grpc_port),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,  # its own log lines would interleave with ours
        start_new_session=outlive,  # a live viewer stays when the run ends or is interrupted
    )


def cmd_view(args: argparse.Namespace) -> int:
    paths = [Path(p) for p in args.recordings]
    if len(paths) > 2:
        print("vservo view: one recording, or two to compare (BASE OTHER)", file=sys.stderr)
        return 2
    try:
        for path in paths:
            rrd_version(path)
    except RecordingError as exc:
        print(f"vservo view: {exc}", file=sys.stderr)
        return 2
    if args.save and len(paths) != 2:
        print("vservo view: --save writes the comparison of two recordings", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="vservo-view-") as tmp:
        if len(paths) == 2:
            out = Path(args.save) if args.save else Path(tmp) / "comparison.rrd"
            try:
                base, other = (read_run(p) for p in paths)
            except RecordingError as exc:
                print(f"vservo view: {exc}", file=sys.stderr)
                return 2
            parts = write_side_by_side(base, other, out)
            for stage, frame in sorted(parts.items(), key=lambda kv: kv[1]):
                print(f"{stage:<11} parts at frame {frame}")
            if not parts:
                print("the two runs do not part")
            if args.save:
                print(f"wrote {out}")
                return 0
            files = [out]
        else:
            files = [p for p in segments(paths[0]) if p.exists()]
        proc = start_viewer(files, web=args.web, web_port=args.web_port, grpc_port=args.port)
        if args.web:
            print(f"web viewer: {web_url(args.web_port, args.port)}  (Ctrl-C stops it)", flush=True)
        try:
            return proc.wait()
        finally:  # Ctrl-C or SIGTERM (deploy.interrupt): the viewer stops with us
            terminate([proc], 5.0)


def wait_listening(port: int, timeout: float = 20.0) -> bool:
    """True once something accepts TCP connections on 127.0.0.1:``port``."""
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "view", help="open a recording, or two side by side, in rerun's viewer (or its web viewer)"
    )
    p.add_argument(
        "recordings",
        nargs="+",
        metavar="RECORDING",
        help="the .rrd file (later .partN.rrd segments are included); two: BASE OTHER on one "
        "frame timeline with their deviations",
    )
    p.add_argument(
        "--save", default=None, metavar="OUT.rrd", help="write the comparison of two, do not open"
    )
    p.add_argument("--web", action="store_true", help="serve the web viewer and print its URL")
    p.add_argument("--web-port", type=int, default=DEFAULT_WEB_PORT)
    p.add_argument("--port", type=int, default=DEFAULT_GRPC_PORT, help="the viewer's gRPC port")
    p.set_defaults(func=cmd_view)


def start_live_viewer(web: bool | None = None) -> tuple[subprocess.Popen[bytes], str, str]:
    """A viewer waiting for a live stream: native where there is a display, else the web
    viewer. Returns (process, the recorder's ``--viewer`` URL, a line telling the user where
    to look). The viewer outlives the run; the user closes it."""
    if web is None:
        web = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    proc = start_viewer([], web=web, outlive=True)
    if not wait_listening(DEFAULT_GRPC_PORT):
        proc.terminate()
        raise SystemExit(f"vservo: the viewer did not listen on port {DEFAULT_GRPC_PORT}")
    where = (
        f"live web viewer: {web_url(DEFAULT_WEB_PORT, DEFAULT_GRPC_PORT)} (pid {proc.pid})"
        if web
        else f"live viewer open (pid {proc.pid})"
    )
    return proc, grpc_url(DEFAULT_GRPC_PORT), where
