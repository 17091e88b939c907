"""Sweeps and Monte Carlo dry runs: many ``vpsim run``s over a grid of settings and seeds, on
Dask (``vpsim sweep``)."""
