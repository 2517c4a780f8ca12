"""Which modules a training configuration passes through before the first epoch starts
(issue 39): ``protocolscope.train`` of a 1-epoch Switch run, with a profile hook that
notes the module of every Python frame holding a ``TrainConfig`` among its arguments,
until the learner's first ``train_epoch``.  Works on this package and on older
revisions (run it with that revision on ``PYTHONPATH``).

    python analysis/tools/config_path.py
    PYTHONPATH=/path/to/old/checkout python analysis/tools/config_path.py
"""

from __future__ import annotations

import sys
import tempfile


def main() -> int:
    import protocolscope as ps

    seen: list[str] = []
    state = {"done": False}

    def hook(frame, event, arg):  # noqa: ARG001 - the profile hook's signature
        if state["done"] or event != "call":
            return
        if frame.f_code.co_name == "train_epoch":
            state["done"] = True
            return
        module = frame.f_globals.get("__name__", "")
        if not module.startswith("protocolscope") or module in seen:
            return
        code = frame.f_code
        for name in code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]:
            value = frame.f_locals.get(name)
            values = value if isinstance(value, (list, tuple)) else [value]
            if any(isinstance(v, ps.TrainConfig) for v in values):
                seen.append(module)
                break

    config = ps.TrainConfig(game="switch", epochs=1, eval_every=1, eval_episodes=10,
                            batch_size=4, hidden=8)
    with tempfile.TemporaryDirectory() as out:
        sys.setprofile(hook)
        try:
            ps.train(config, out, quiet=True)
        finally:
            sys.setprofile(None)
    print(f"{len(seen)} modules: " + ", ".join(seen))
    return 0


if __name__ == "__main__":
    sys.exit(main())
