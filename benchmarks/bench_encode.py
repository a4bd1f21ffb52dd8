"""CPU µs per obs to write a twin's three outputs (pred, params, policy): the writer of a base
revision (``--base``, default main) against this tree's, in one process, interleaved.

    .venv/bin/python benchmarks/bench_encode.py                   # vs main, shed levels 0 and 4
    .venv/bin/python benchmarks/bench_encode.py --base 5803dce --shed 4 --rounds 9

The values are those of real steps: a twin (this tree's ``TwinCore``, default config) runs the
synthetic corridor past the J2 window at each level, and its outputs give each obs' values
(the trainer's ``StepResult``, the closed-form headway, the decision's fields). Timed per obs,
as ``TwinCore._train`` does it: the clipped values tuples, ``encode_head``, the three
``encode_values_head`` calls and the section's keys (the base's lines of ``_train`` with the
base's ``twin/messages.py``, loaded from git as a module of its own; this tree's lines with
this tree's). Every payload of both is checked to be the twin's own bytes first. Each timed
pass over the obs (in time order) starts with no section's keys (nor memo of its floats,
``messages.new_memo``), so each obs finds what its section's earlier obs left, as in a twin.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

from hqm_twin.publishers.synthetic import make_corridor
from hqm_twin.twin import messages
from hqm_twin.twin.core import TwinConfig, TwinCore
from hqm_twin.twin.hqm import Theta
from hqm_twin.twin.messages import Params, Policy, Pred, decode, key_of
from hqm_twin.twin.policy import HeadwayPolicy
from hqm_twin.twin.trainer import StepResult

ROOT = Path(__file__).resolve().parent.parent


def load_base(rev: str) -> ModuleType:
    """``twin/messages.py`` of git revision ``rev``, as a module of its own."""
    src = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:twin/messages.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = Path(tempfile.mkdtemp()) / "base_messages.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("base_messages", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["base_messages"] = mod  # (dataclasses looks its module up)
    spec.loader.exec_module(mod)
    return mod


def steps(sections: int, warm: int, n: int, shed: int) -> list[tuple[Any, ...]]:
    """Per obs past ``warm`` steps at level ``shed``: the values ``_train`` writes from, and
    the three payloads the twin published."""
    cor = make_corridor(sections, warm + n, seed=11)
    core = TwinCore(TwinConfig())
    out = []
    for t in range(warm + n):
        for s in cor:
            o = s.obs(t, "r1")
            res = core.handle(key_of(s.name, "obs"), o.encode(), shed if t >= warm else 0)
            if t < warm:
                continue
            pr, pa, po = (decode(p) for _, p in res[:3])
            assert isinstance(pr, Pred) and isinstance(pa, Params) and isinstance(po, Policy)
            r = StepResult(
                Theta(pa.T_s, pa.rho, pa.F_veh_per_h, pa.gamma),
                pa.T_steps,
                pr.cost,
                pr.m_hat,
                pr.n_hat,
                pa.iterations,
                pa.evaluations,
                pr.forecast_total,
                pr.forecast_lo,
                pr.forecast_hi,
                pr.verified_total,
                po.b_veh_per_h,
                pa.shed,
            )
            hp = HeadwayPolicy(po.delta_star_s, po.finite, po.reason)
            if po.applied_s is None:
                extra: tuple[Any, ...] = (None, "", "", None, None, "", None, None, None)
            else:
                extra = (
                    po.applied_s,
                    po.decision,
                    po.decision_reason,
                    po.theta_change,
                    po.string_pass_s,
                    po.method,
                    po.model_best_s,
                    po.model_gain_s,
                    po.model_margin_s,
                )
            head = (o.run_id, o.section, pr.seq, o.t, o.dt_s, o.seq)
            args = (core.out_version, head, o.m, o.n, o.l, r, hp, extra, core)
            out.append((args, res[:3]))
    return out


def write_base(M: ModuleType, args: tuple[Any, ...], cache: dict[str, Any]) -> list[Any]:
    """The base's lines of ``TwinCore._train`` (5803dce) that write the outputs."""
    v, (run_id, section, seq, t, dt_s, obs_seq), m, n, l, r, hp, extra, core = args
    _pos = _pos_base
    th = r.theta
    F, gamma = th.F_veh_per_h, th.gamma
    total = m + n
    err = abs(r.m_hat + r.n_hat - total) / total if total > 0 else None
    cost = _pos(r.cost)
    tcfg = core.cfg.trainer
    head = M.encode_head((run_id, section, seq, t, dt_s, obs_seq))
    pred = M.encode_values_head(
        M.Pred,
        v,
        head,
        (
            *(run_id, section, seq, t, dt_s, obs_seq),
            _pos(r.m_hat),
            _pos(r.n_hat),
            m,
            n,
            err,
            cost,
            core._horizons,
            tuple([x if x > 0.0 else 0.0 for x in r.forecast_total]),
            tuple([None if x is None else x if x > 0.0 else 0.0 for x in r.verified_total]),
            tuple([x if x > 0.0 else 0.0 for x in r.forecast_lo]),
            tuple([x if x > 0.0 else 0.0 for x in r.forecast_hi]),
        ),
    )
    params = M.encode_values_head(
        M.Params,
        M.SHED_VERSION if r.shed else v,
        head,
        (
            *(run_id, section, seq, t, dt_s, obs_seq),
            *(th.T_s, r.T_steps, th.rho, F, gamma, cost, r.iterations, r.evaluations),
            *(tcfg.objective, tcfg.mode, tcfg.rule, r.shed),
        ),
    )
    policy = M.encode_values_head(
        M.Policy,
        v,
        head,
        (
            *(run_id, section, seq, t, dt_s, obs_seq),
            *(hp.delta_star_s, hp.finite, hp.reason, r.b_veh_per_h, F, gamma, l),
            *extra,
        ),
    )
    keys = cache.get(section)
    if keys is None:
        p = core.cfg.prefix
        keys = cache[section] = tuple(key_of(section, k, p) for k in ("pred", "params", "policy"))
    return [(keys[0], pred), (keys[1], params), (keys[2], policy)]


def _pos_base(x: float) -> float:
    return x if x > 0.0 else 0.0


def write_new(M: ModuleType, args: tuple[Any, ...], cache: dict[str, Any]) -> list[Any]:
    """This tree's lines of ``TwinCore._train`` that write the outputs."""
    v, (run_id, section, seq, t, dt_s, obs_seq), m, n, l, r, hp, extra, core = args
    th = r.theta
    F, gamma = th.F_veh_per_h, th.gamma
    total = m + n
    err = abs(r.m_hat + r.n_hat - total) / total if total > 0 else None
    cost, mh, nh = r.cost, r.m_hat, r.n_hat
    cost = cost if cost > 0.0 else 0.0
    tcfg = core.cfg.trainer
    head = M.encode_head((run_id, section, seq, t, dt_s, obs_seq))
    keys = cache.get(section)
    if keys is None:
        p = core.cfg.prefix
        keys = cache[section] = (
            *(key_of(section, k, p) for k in ("pred", "params", "policy")),
            M.new_memo(),
        )
    memo = keys[3]
    pred = M.encode_values_head(
        M.Pred,
        v,
        head,
        (
            *(run_id, section, seq, t, dt_s, obs_seq),
            mh if mh > 0.0 else 0.0,
            nh if nh > 0.0 else 0.0,
            m,
            n,
            err,
            cost,
            core._horizons,
            tuple([x if x > 0.0 else 0.0 for x in r.forecast_total]),
            tuple([None if x is None else x if x > 0.0 else 0.0 for x in r.verified_total]),
            tuple([x if x > 0.0 else 0.0 for x in r.forecast_lo]),
            tuple([x if x > 0.0 else 0.0 for x in r.forecast_hi]),
        ),
        memo,
    )
    params = M.encode_values_head(
        M.Params,
        M.SHED_VERSION if r.shed else v,
        head,
        (
            *(run_id, section, seq, t, dt_s, obs_seq),
            *(th.T_s, r.T_steps, th.rho, F, gamma, cost, r.iterations, r.evaluations),
            *(tcfg.objective, tcfg.mode, tcfg.rule, r.shed),
        ),
        memo,
    )
    policy = M.encode_values_head(
        M.Policy,
        v,
        head,
        (
            *(run_id, section, seq, t, dt_s, obs_seq),
            *(hp.delta_star_s, hp.finite, hp.reason, r.b_veh_per_h, F, gamma, l),
            *extra,
        ),
        memo,
    )
    return [(keys[0], pred), (keys[1], params), (keys[2], policy)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default="main", help="git revision of the writer compared")
    ap.add_argument("--shed", default="0,4", help="shed levels, comma-separated")
    ap.add_argument("--sections", type=int, default=20)
    ap.add_argument("--warm", type=int, default=500, help="steps before (J2 window: 459)")
    ap.add_argument("--steps", type=int, default=300, help="steps timed")
    ap.add_argument("--rounds", type=int, default=7, help="timed passes of each, interleaved")
    a = ap.parse_args()
    base = load_base(a.base)
    rev = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", a.base], capture_output=True, text=True
    ).stdout.strip()
    print(f"{a.sections} sections, steps {a.warm}..{a.warm + a.steps}, base {a.base} ({rev})")
    for shed in [int(x) for x in a.shed.split(",") if x.strip()]:
        obs = steps(a.sections, a.warm, a.steps, shed)
        caches: tuple[dict[str, Any], dict[str, Any]] = ({}, {})
        for args, want in obs:  # the same keys and bytes as the twin's, both
            assert write_base(base, args, caches[0]) == want, "base"
            assert write_new(messages, args, caches[1]) == want, "new"
        us: dict[str, list[float]] = {"base": [], "new": []}
        for i in range(a.rounds):
            order = [("base", base, write_base), ("new", messages, write_new)]
            for name, M, write in order if i % 2 == 0 else order[::-1]:
                cache: dict[str, Any] = {}
                c0 = time.process_time()
                for args, _ in obs:
                    write(M, args, cache)
                us[name].append((time.process_time() - c0) / len(obs) * 1e6)
        b, nw = min(us["base"]), min(us["new"])
        mb, mn = statistics.median(us["base"]), statistics.median(us["new"])
        print(
            f"  shed {shed}: base {b:6.2f} us/obs (median {mb:6.2f}), "
            f"new {nw:6.2f} us/obs (median {mn:6.2f}): new/base {nw / b:.3f} "
            f"({len(obs)} obs x {a.rounds} rounds)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
