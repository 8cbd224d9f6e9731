"""A service whose loop hangs once it is ready while its heartbeat thread keeps reporting: a
deadlock as the supervisor sees it. Run as ``python tests/hung_loop.py NAME <service args>``
by tests/test_watchdog.py; the restarted process (``--set`` marks nothing) hangs again."""

from __future__ import annotations

import sys
import threading

from vservo.shared.runtime import Service


def loop(svc: Service) -> None:
    svc.ready()
    svc.log.info("ready; now the loop blocks for good")
    threading.Event().wait()  # never checks svc.loop_ending again


if __name__ == "__main__":
    raise SystemExit(Service(sys.argv[1], argv=sys.argv[2:]).run(loop))
