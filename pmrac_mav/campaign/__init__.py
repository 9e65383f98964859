"""Monte-Carlo campaigns: many fault/wind draws, every controller on the same draws.

:mod:`.spec` (the validated spec, reproducible draws), :mod:`.execute` (chunks
of flights on a local process pool or a Dask cluster), :mod:`.store` (the
kill-safe Parquet dataset), :mod:`.report` (Markdown summary and figures),
:mod:`.bench` (parallel efficiency and overheads), :mod:`.cli` (``pmrac-mav
campaign``).  pyarrow, distributed and tqdm come with the ``campaign`` extra.
"""
