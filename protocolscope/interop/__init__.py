"""Other libraries: the games as PettingZoo environments (:mod:`.pettingzoo_env`),
decentralised agents (:mod:`.agents`) and a ParallelEnv game played unwrapped
(:mod:`.unwrapped`).  docs/ecosystem.md.
"""
