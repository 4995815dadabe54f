"""Monte-Carlo campaigns (SPEC section 8): many verified runs of one scenario's compiled
controllers over drawn starts, true parameters and a grid of deployment settings, on Dask.

``spec`` reads and validates the campaign file; ``draw`` turns (seed, run index) into one
run's scenario; ``worker`` runs batches of runs on a Dask worker (one compiled library per
controller set and process); ``engine`` starts or joins the cluster and collects batches as
they finish; ``store`` keeps runs.csv append-only and resumable; ``summary`` and ``figures``
write the final files. ``python -m sim.campaign`` is the command line.

This package imports no Dask at import time: a worker unpickling a task imports only what it
runs.
"""
