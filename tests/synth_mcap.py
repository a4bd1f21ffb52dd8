"""A test fixture: a synthetic MCAP recording, written by the recorder's own format module.

One channel per key (topic ``hqm/<section>/<kind>``, message encoding ``json``, schema
``hqm.<kind>`` / ``jsonschema``), the payload bytes verbatim, ``log_time`` = a made-up
receive time in ns. The numbers are plausible (a queue that builds and drains, a twin that
tracks it with an error, θ drifting from the paper's nominal towards its learned values,
Δ* null while F <= b), not a simulation. Deterministic for a seed.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import BinaryIO

import numpy as np
from hqm_twin.recorder.mcap_format import McapFile
from hqm_twin.twin import messages as M

T0_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z, a fixed made-up receive time


@dataclass
class SynthRecording:
    """What was written, for tests to compare the viewer's output against."""

    path: str
    messages: list[tuple[str, int, bytes]] = field(default_factory=list)  # topic, log_ns, data
    malformed: int = 0


class _Writer:
    """McapFile (the one MCAP format module) with chunks closed at ``chunk_size`` bytes."""

    def __init__(self, f: BinaryIO, chunk_size: int) -> None:
        self.file = McapFile(f, profile="", library="hqm-twin test fixture")
        self.chunk_size = chunk_size

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        return self.file.register_schema(name, encoding, data)

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        return self.file.register_channel(topic, message_encoding, schema_id, {})

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        self.file.add_message(channel_id, log_time, data, publish_time, sequence)
        if self.file.chunk_bytes >= self.chunk_size:
            self.file.end_chunk()

    def finish(self) -> None:
        self.file.finish()


def _writer(f: BinaryIO, chunk_size: int) -> _Writer:
    return _Writer(f, chunk_size)


def write_synthetic(
    path: str | os.PathLike[str],
    *,
    steps: int = 300,
    sections: tuple[str, ...] = ("s1",),
    seed: int = 1,
    dt_s: float = 1.0,
    malformed: bool = True,
    status_every: int = 60,
    keep: bool = True,
    finish: bool = True,
    chunk_size: int = 1 << 20,
    speed_drop: bool = True,
    decision: bool = False,
    model: bool = False,
) -> SynthRecording:
    """Write ``steps`` steps of obs, pred, params, policy per section (+ status, control and,
    with ``malformed``, a few bad payloads). ``finish=False`` leaves the file without footer,
    like a recorder that was killed. ``keep`` returns the messages written. ``decision``: the
    policies carry the guarded decision (v3); ``model``: the model-based one (v5) and the obs the
    roadside unit's view of the approach (v4 up_eta, 15 bins of 5 s; none on every 50th step)."""
    rng = np.random.default_rng(seed)
    out = SynthRecording(str(path))
    with open(path, "wb") as f:
        w = _writer(f, chunk_size)
        channels: dict[str, int] = {}
        schemas: dict[str, int] = {}

        def channel(topic: str, kind: str) -> int:
            if topic not in channels:
                if kind not in schemas:
                    schemas[kind] = w.register_schema(
                        name=M.schema_name(kind),
                        encoding="jsonschema",
                        data=json.dumps(M.json_schema(kind)).encode(),
                    )
                channels[topic] = w.register_channel(
                    topic=topic, message_encoding="json", schema_id=schemas[kind]
                )
            return channels[topic]

        seqs: dict[str, int] = {}

        def put(topic: str, kind: str, data: bytes, log_ns: int) -> None:
            cid = channel(topic, kind)
            seq = seqs.get(topic, 0)
            seqs[topic] = seq + 1
            w.add_message(
                channel_id=cid, log_time=log_ns, data=data, publish_time=log_ns, sequence=seq
            )
            if keep:
                out.messages.append((topic, log_ns, data))

        l_ = 10
        L_m = 1000.0
        state = {s: {"m": 20.0, "n": 10.0} for s in sections}
        for t in range(steps):
            frac = t / max(steps - 1, 1)
            v = 100.0 - (40.0 * frac if speed_drop else 0.0)
            base_ns = T0_NS + t * round(dt_s * 1e9)
            for si, sec in enumerate(sections):
                st = state[sec]
                wave = 1.0 + 0.5 * math.sin(2 * math.pi * t / 900.0 + si)
                a = int(rng.poisson(1.0 * wave))
                b = l_ * int(rng.random() < 0.04 * wave)
                st["m"] = max(0.0, st["m"] + a - rng.poisson(1.0 * wave) + rng.normal(0, 0.3))
                st["n"] = max(0.0, st["n"] + b - (l_ if rng.random() < 0.04 else 0))
                m, n = round(st["m"]), round(st["n"])
                headway = 4.0 + (t // 600) * 0.5
                common = {"run_id": "synth", "section": sec, "t": t, "dt_s": dt_s}
                ns = base_ns + si * 1000
                obs = M.Obs(
                    seq=t,
                    a=a,
                    b=b,
                    m=m,
                    n=n,
                    l=l_,
                    v_free_kmh=v,
                    L_m=L_m,
                    headway_s=headway,
                    **common,
                    **(
                        {
                            "up_eta_bin_s": 5.0,
                            "up_eta_a": tuple(int(x) for x in rng.poisson(2.0, 15)),
                            "up_eta_b": tuple(l_ * int(x) for x in rng.random(15) < 0.1),
                        }
                        if model and t % 50
                        else {}
                    ),
                )
                put(obs.key(), "obs", obs.encode(), ns + 100)
                m_hat = max(0.0, m + float(rng.normal(0, 2.0)))
                n_hat = max(0.0, n + float(rng.normal(0, 1.5)))
                tot = m + n
                err = abs((m_hat + n_hat) - tot) / tot if tot > 0 else None
                pred = M.Pred(
                    seq=t,
                    obs_seq=t,
                    m_hat=m_hat,
                    n_hat=n_hat,
                    m=m,
                    n=n,
                    error=err,
                    cost=float(rng.random()),
                    forecast_h_s=(60, 300),
                    forecast_total=(tot + 1.0, tot + 2.0),
                    forecast_lo=(tot - 3.0, tot - 5.0),
                    forecast_hi=(tot + 4.0, tot + 9.0),
                    verified_total=(None, None),
                    **common,
                )
                put(pred.key(), "pred", pred.encode(), ns + 200)
                k = min(1.0, t / 400.0)
                T_s = 37.0 + (31.0 - 37.0) * k + float(rng.normal(0, 0.5))
                F = 3600.0 + 400.0 * k
                gamma = 2.0 + 1.0 * k
                params = M.Params(
                    seq=t,
                    obs_seq=t,
                    T_s=T_s,
                    T_steps=max(1, round(T_s / dt_s)),
                    rho=0.5 + 0.4 * k,
                    F_veh_per_h=F,
                    gamma=gamma,
                    cost=float(rng.random()),
                    iterations=int(rng.integers(0, 5)),
                    evaluations=int(rng.integers(5, 50)),
                    objective="J2",
                    mode="fast",
                    rule="work_conserving",
                    **common,
                )
                put(params.key(), "params", params.encode(), ns + 300)
                b_rate = 1270.0 + 3000.0 * max(0.0, math.sin(2 * math.pi * t / 700.0)) ** 8
                finite = F > b_rate
                delta = (l_ / gamma) / (F - b_rate) * 3600.0 if finite else None
                policy = M.Policy(
                    seq=t,
                    obs_seq=t,
                    delta_star_s=delta,
                    finite=finite,
                    reason="" if finite else "F <= b",
                    b_veh_per_h=b_rate,
                    F_veh_per_h=F,
                    gamma=gamma,
                    l=l_,
                    **common,
                    # schema 3: the guarded decision (sure when finite, else F <= b)
                    **(
                        {
                            "applied_s": delta if finite else 0.0,
                            "decision": "sure" if finite else "F_le_b",
                            "decision_reason": "" if finite else "F <= b: keeps 0",
                            "theta_change": 0.01,
                            "string_pass_s": 1.0,
                        }
                        if decision or model
                        else {}
                    ),
                    **(
                        {
                            "method": "model",
                            "model_best_s": float(rng.integers(0, 13)),
                            "model_gain_s": float(rng.normal(0, 0.5)),
                            "model_margin_s": 0.2,
                        }
                        if model
                        else {}
                    ),
                )
                put(policy.key(), "policy", policy.encode(), ns + 400)
                if t % 60 == 0:
                    ctl = M.Control(seq=t // 60, headway_s=headway, **common)
                    put(ctl.key(), "control", ctl.encode(), ns + 500)
                if status_every and t % status_every == 0:
                    status = M.Status(
                        seq=t // status_every,
                        role="twin",
                        sections=len(sections),
                        received=4 * t,
                        accepted=t,
                        rejected={"nan": t // 120, "gap": t // 300},
                        events={},
                        **common,
                    )
                    put(status.key(), "status", status.encode(), ns + 600)
                if malformed and sec == sections[0] and t in (7, steps // 2):
                    put(f"hqm/{sec}/obs", "obs", b"{not json", ns + 700)
                    bad = obs.to_dict() | {"m": -3}
                    put(f"hqm/{sec}/obs", "obs", json.dumps(bad).encode(), ns + 800)
                    out.malformed += 2
        if finish:
            w.finish()
        # else: no footer and the open chunk is lost, like a recorder that was killed
    return out
