"""``vservo bench campaign``: Monte Carlo over initial poses and perturbations, per controller
configuration.

Every configuration runs the same trials (``sampling``: what trial k draws, each concern from
a random stream of its own), each a lockstep ``vservo run`` in its own Zenoh namespace and
port. Lockstep runs are deterministic, so a run gives the same result wherever it runs.

Every run is a task of a Dask cluster (``distributed``; ``task``): by default one in this
process, ``--workers`` runs at a time; with ``--scheduler`` an existing cluster's, one run per
worker thread. Each worker thread keeps a stack of its own (``server``: a trial server process)
that serves its runs one after another as episodes of one supervisor, without starting its
processes again; a stack that failed is replaced by a fresh one. A worker that dies takes its
stacks with it, and the scheduler runs its runs again elsewhere. Each run's row is written
atomically as ``trial-K-CONFIG.json`` in the campaign's folder (``results``), so ``--resume``
continues a campaign stopped at any moment without doing a run twice or losing one.

Failure causes: ``lost`` (the target was lost on the last frame), ``not-converged`` (the
iteration limit came first), ``wandering``, ``diverging`` or ``no-progress`` (a bound of the
run stopped servoing: ``shared.control.safety``), ``stack`` (the stack failed or stalled).
"""
