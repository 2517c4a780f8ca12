"""Runs on disk: the run directory (:mod:`.rundir`), checkpoints (:mod:`.checkpoint`) and
crash-safe storage (:mod:`.storage`).  docs/rundir.md, docs/reliability.md.
"""
