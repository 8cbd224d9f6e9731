"""``vservo bench …``: benchmarks that print a table and save their numbers as JSON
(``--json``). One module per bench (the campaign a package; its ``command``), each with its
``add_parser``; ``common`` holds what they share. Benches sit above the deployment
(``deploy.runner``, ``deploy.supervisor``) and use it as a user would; nothing below imports
them."""

from __future__ import annotations

from typing import Any

from vservo.deploy.bench import (
    faults,
    features,
    lens,
    loop,
    matching,
    robust,
    servo,
    soak,
)
from vservo.deploy.bench.campaign import command as campaign

BENCHES = (features, robust, matching, lens, loop, servo, campaign, faults, soak)


def add_parser(sub: Any) -> None:
    """``vservo bench`` and one sub-command per bench."""
    p = sub.add_parser("bench", help="benchmarks (print a table, --json saves it)")
    bsub = p.add_subparsers(dest="bench", required=True)
    for bench in BENCHES:
        bench.add_parser(bsub)
