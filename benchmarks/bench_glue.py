"""CPU µs of the parts of one trainer step and decision around the compiled kernels, on one
warm section (the Python glue that shed levels 3 and 4 pay at every obs).

    .venv/bin/python benchmarks/bench_glue.py            # every part
    .venv/bin/python benchmarks/bench_glue.py push kernel # some

Each part runs ``--n`` times on its own copy of the state, three times; the least is reported
(CPU time of this process). ``dispatch19`` is numba's dispatch of a 19-argument call of the
argument types ``_kernel.step_search`` takes (a kernel that does nothing), ``dispatch1`` one
of one array: the share of ``kernel`` that is the call, not the search.
"""

from __future__ import annotations

import argparse
import copy
import time
from collections.abc import Callable

import numpy as np
from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin import _kernel, forecast, policy
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.messages import key_of
from numba import njit


def warm_section(steps: int = 600):
    corridor = make_corridor(1, steps + 10, seed=11)
    core = TwinCore(TwinConfig())
    s = corridor[0]
    for t in range(steps):
        core.handle(key_of(s.name, "obs"), s.obs(t, "r1").encode())
    return next(iter(core.sections.values()))


def parts(st) -> dict[str, Callable[[int], None]]:
    tr = st.trainer

    def update(shed: int) -> Callable[[int], None]:
        def run(n: int) -> None:
            u = copy.deepcopy(tr).update
            for _ in range(n):
                u(1.0, 0, 20.0, 3.0, 30.0, None, shed)

        return run

    def kernel(n: int) -> None:
        s = copy.deepcopy(tr)
        s.update(1.0, 0, 20.0, 3.0, 30.0, None, 4)
        t, th, ss = s.t, s._theta_buf, _kernel.step_search
        s0 = max(0, t - s.W + 1)
        for _ in range(n):
            ss(
                s._rng_h, th, s._conf_shed[2], s._steps, s._lo, s._hi, s._model, s.ring.rows,
                1.0, 0, 23.0, s0, t, s._out, s._best, s._wpow, s._Hs, s.dt_s, s._ver, s.n_b,
            )  # fmt: skip

    def persist(n: int) -> None:
        s = copy.deepcopy(tr)
        for _ in range(n):
            forecast.persist(s.fc_state, s.fc_cfg, 23.0)

    def fstep(n: int) -> None:
        s = copy.deepcopy(tr)
        means = tuple(s._fc_means.tolist())
        for _ in range(n):
            forecast.step(s.fc_state, s.fc_cfg, 20.0, means)

    def push(n: int) -> None:
        w = copy.deepcopy(st.theta_hist)
        t0 = tr.t + 10
        for i in range(n):
            w.push(t0 + i, 3600.0, 2.0, 1.0)  # θ held

    def dstar(n: int) -> None:
        for _ in range(n):
            policy.delta_star(10, 2.5, 3600.0, 500.0)

    hp = policy.delta_star(10, 2.5, 3600.0, 500.0)
    mc = policy.ModelChoice(3.0, 0.05, 0.2, True)

    def decide(n: int) -> None:
        for _ in range(n):
            policy.decide_model_values(hp, 0.01, 300.0, mc, 10, 100.0)

    def headway(n: int) -> None:
        s = copy.deepcopy(tr)
        for _ in range(n):
            policy.model_choice(*s.headway_values(policy.MODEL_GRID_S, policy.MODEL_DRAIN_S))

    return {
        "update3": update(3),
        "update4": update(4),
        "kernel": kernel,
        "persist": persist,
        "fstep": fstep,
        "push": push,
        "dstar": dstar,
        "decide": decide,
        "headway": headway,
        "dispatch19": dispatch(19),
        "dispatch1": dispatch(1),
    }


@njit
def _nothing20(a, b, c, d, e, f, g, h, i, j, k, l, m, n, o, p, q, r, s, t):
    return 1, 2, 3.0


@njit
def _nothing1(a):
    return 1, 2, 3.0


def dispatch(k: int) -> Callable[[int], None]:
    def run(n: int) -> None:
        th, ring, out = np.empty(4), np.zeros((12, 2048)), np.empty((9, 6))
        args: tuple = (th,)
        if k == 19:
            args = (
                (1, 2), th, th.copy(), th.copy(), th.copy(), th.copy(), (3.0, 1, 1, 0.99), ring,
                1.0, 0, 20.0, 500, 1000, out, np.empty(6), np.empty(459),
                np.array([60, 300]), 1.0, np.empty(2), 600,
            )  # fmt: skip
        f = _nothing20 if k == 19 else _nothing1
        f(*args)
        for _ in range(n):
            f(*args)

    return run


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("parts", nargs="*")
    ap.add_argument("--n", type=int, default=20000)
    a = ap.parse_args()
    todo = parts(warm_section())
    for name in a.parts or list(todo):
        best = np.inf
        for _ in range(3):
            c0 = time.process_time()
            todo[name](a.n)
            best = min(best, (time.process_time() - c0) / a.n * 1e6)
        print(f"  {name:12s} {best:8.2f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
