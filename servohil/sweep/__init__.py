"""Sweeps: many offline runs from one specification, on the local cores or a Dask cluster.

`spec` reads the TOML specification and expands it into runs (a grid, times Monte-Carlo
draws, each run's values fixed by its seed); `engine` maps a function over tasks on a
local process pool or a ``dask.distributed`` scheduler, a failure becoming that task's
error, never the sweep's; `offline` is one run (plant and model with the run's values,
`simulation.simulate`, its errors); `table` writes the rows and the summary plot.
"""
