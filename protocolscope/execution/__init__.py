"""Execution: what plays an episode (:mod:`.policy`), the one play loop at execution
(:mod:`.play`: evaluation, sampling, interventions) and greedy evaluation
(:mod:`.evaluate`).  docs/analysis.md.
"""
