"""Training: one batch of episodes through the network (:mod:`.rollout`), one learner for
any number of runs (:mod:`.learner`), the loop (:mod:`.loop`) and its callbacks
(:mod:`.callbacks`), populations (:mod:`.population`), the compiled epoch
(:mod:`.compiled`), the original code's optimiser (:mod:`.optim`), run options
(:mod:`.runoptions`), stop signals (:mod:`.signals`), the memory estimate
(:mod:`.memory`) and the speed benchmark (:mod:`.bench`).  docs/learners.md.
"""
