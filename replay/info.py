"""``hqm info FILE.mcap ...``: what a recording holds, in the spirit of ``ros2 bag info`` and
``mcap info``.

Per file: its state (``complete``; ``recovered`` when it has no footer and was read by the
crash-tolerant scan, with what the cut cost; ``damaged`` when a record inside it is corrupt),
size, library, compression (chunks, compressed and uncompressed bytes), the simulated time
range (first and last step t, dt, and that as h:mm:ss), the testbed's road (from the
scenario config of ``hqm.run``: road.upstream_m, section length, lanes), the wall-clock span
of its log times, messages per channel with their schema, encoding and t range, the metadata
records and the attachments. Every chunk is read (CRC checked), so ``complete`` means every
message reads back.

``--json`` prints the same as one JSON object per file (a list), for scripts and CI. Exit 0
when every file reads (complete or recovered), 1 when one is damaged or unreadable, 2 when one
is no recording at all.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import re
import sys
from pathlib import Path
from typing import Any

from hqm_twin.recorder.mcap_format import chunk_header
from hqm_twin.replay.reader import NotARecording, RecordingError, open_recording

_T_RE = re.compile(rb'"t"\s*:\s*(\d+)\s*[,}]')
_DT_RE = re.compile(rb'"dt_s"\s*:\s*([0-9.eE+-]+)\s*[,}]')
VALUE_WIDTH = 72  # metadata values longer than this are shortened in the text form


def inspect(path: str | Path) -> dict[str, Any]:
    """Everything ``hqm info`` says about one file, as a dict. Raises RecordingError."""
    rec = open_recording(path)
    p = Path(path)
    size = p.stat().st_size
    channels: dict[str, dict[str, Any]] = {}
    for c in rec.channels.values():
        channels[c.topic] = {
            "messages": 0,
            "schema": c.schema_name,
            "encoding": c.message_encoding,
            "first_t": None,
            "last_t": None,
        }
    t_min = t_max = None
    dt_s = None
    read = 0
    damage = ""
    try:
        for m in rec.messages():
            read += 1
            ch = channels[m.topic]
            ch["messages"] += 1
            mt = _T_RE.search(m.data)
            if mt is None:
                continue
            t = int(mt.group(1))
            if ch["first_t"] is None:
                ch["first_t"] = t
            ch["last_t"] = t
            if m.kind == "obs":
                t_min = t if t_min is None else min(t_min, t)
                t_max = t if t_max is None else max(t_max, t)
                if dt_s is None and (md := _DT_RE.search(m.data)):
                    try:
                        dt_s = float(md.group(1))
                    except ValueError:
                        dt_s = None
    except RecordingError as e:
        damage = str(e).removeprefix(f"{p}: ")
    rc = rec.recovery
    reason = rc.reason
    if not damage and rec.skipped:  # the reader skipped unreadable chunks and went on
        damage = "; ".join(rec.describe_skipped())
    if damage or (reason and ("corrupt" in reason or "invalid" in reason)):
        state = "damaged"
    elif rec.complete:
        state = "complete"
    else:
        state = "recovered"
    comp: dict[str, dict[str, int]] = {}
    with open(p, "rb") as f:
        for off in rec.chunk_offsets:
            try:
                name, csize, usize = chunk_header(f, off)
            except (OSError, ValueError, Exception):  # a header the scan did not vet
                continue
            c = comp.setdefault(name or "none", {"chunks": 0, "compressed": 0, "uncompressed": 0})
            c["chunks"] += 1
            c["compressed"] += csize
            c["uncompressed"] += usize
    if t_min is None:  # no obs: fall back to any message that carries a t
        ts = [c["first_t"] for c in channels.values() if c["first_t"] is not None]
        te = [c["last_t"] for c in channels.values() if c["last_t"] is not None]
        t_min, t_max = (min(ts), max(te)) if ts else (None, None)
    recover_meta = rec.metadata.get("hqm.recover")
    return {
        "path": str(p),
        "state": state,
        "recovered_by_hqm_recover": recover_meta,
        "problem": damage or reason,
        "bytes": size,
        "bytes_unreadable": rc.file_size - rc.bytes_read if rc.tail_cut else 0,
        "library": rec.header_library,
        "profile": rec.header_profile,
        "messages": read,
        "messages_indexed": rc.messages,
        "chunks": comp,
        "sim": {
            "first_t": t_min,
            "last_t": t_max,
            "dt_s": dt_s,
            "duration_s": (t_max - t_min + 1) * dt_s
            if t_min is not None and t_max is not None and dt_s
            else None,
        },
        "log_time": {
            "start_ns": rc.first_log_time_ns,
            "end_ns": rc.last_log_time_ns,
            "duration_s": rc.duration_s,
        },
        "channels": dict(sorted(channels.items())),
        "road": _road(rec.metadata),
        "metadata": rec.metadata,
        "attachments": [
            {"name": n, "media_type": mt, "bytes": len(d)} for n, mt, d in rec.attachments
        ],
    }


def _road(metadata: dict[str, dict[str, str]]) -> dict[str, Any] | None:
    """The testbed's road (``[road]`` of the scenario) from ``hqm.run``'s scenario_config,
    None when the recording has none (a synthetic corridor, a bare ``hqm record``)."""
    try:
        road = json.loads(metadata["hqm.run"]["scenario_config"])["road"]
    except (KeyError, TypeError, ValueError):
        return None
    return road if isinstance(road, dict) else None


def _bytes(n: int) -> str:
    x = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if x < 1024 or unit == "GiB":
            return f"{n:,} B" if unit == "B" else f"{x:,.1f} {unit}"
        x /= 1024
    return f"{n} B"  # pragma: no cover


def _hms(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _wall(ns: int | None) -> str:
    if ns is None:
        return "—"
    t = dt.datetime.fromtimestamp(ns / 1e9, tz=dt.UTC)
    return t.strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"


def _short(value: str) -> str:
    v = " ".join(value.split())
    return v if len(v) <= VALUE_WIDTH else v[: VALUE_WIDTH - 1] + "…"


def render(info: dict[str, Any]) -> str:
    """The text form of :func:`inspect`'s dict."""
    lines: list[str] = []

    def row(label: str, value: str) -> None:
        lines.append(f"{label + ':':<13} {value}")

    row("path", info["path"])
    state = info["state"]
    if state == "complete":
        st = "complete (summary, indexes and footer; every chunk reads back)"
        rm = info["recovered_by_hqm_recover"]
        if rm:
            st += f"; made by hqm recover from {rm.get('source', '?')}"
            if rm.get("source_bytes_unreadable", "0") != "0":
                st += f" ({int(rm['source_bytes_unreadable']):,} bytes of it were unreadable)"
    elif state == "recovered":
        st = (
            f"recovered: no footer (the recorder was killed?), read by scanning; "
            f"{_bytes(info['bytes_unreadable'])} at the end unreadable"
            + (f" ({info['problem']})" if info["problem"] else "")
            + "; `hqm recover` writes a complete copy"
        )
    else:
        st = f"damaged: {info['problem']}; {info['messages']:,} messages in the file"
    row("state", st)
    row("size", _bytes(info["bytes"]))
    row("library", info["library"] or "—")
    comp = info["chunks"]
    if comp:
        parts = []
        for name, c in comp.items():
            ratio = c["uncompressed"] / c["compressed"] if c["compressed"] else 0.0
            n = c["chunks"]
            parts.append(
                f"{name}: {n} chunk{'s' * (n != 1)}, {_bytes(c['uncompressed'])} -> "
                f"{_bytes(c['compressed'])} ({ratio:.1f}x)"
            )
        row("compression", "; ".join(parts))
    else:
        row("compression", "no chunks")
    sim = info["sim"]
    if sim["first_t"] is not None:
        txt = f"t {sim['first_t']}..{sim['last_t']}"
        if sim["dt_s"]:
            txt += (
                f", dt {sim['dt_s']:g} s: {_hms(sim['first_t'] * sim['dt_s'])} – "
                f"{_hms((sim['last_t'] + 1) * sim['dt_s'])} ({sim['duration_s']:,.0f} s)"
            )
        row("sim time", txt)
    else:
        row("sim time", "—")
    road = info.get("road")
    if road:

        def g(k: str) -> str:
            v = road.get(k)
            return f"{v:g}" if isinstance(v, int | float) else "?"

        row(
            "road",
            f"{g('upstream_m')} m before the section (road.upstream_m), section "
            f"{g('length_m')} m, lanes {g('lanes_up')}->{g('lanes_down')}",
        )
    lt = info["log_time"]
    row(
        "wall time",
        f"{_wall(lt['start_ns'])} – {_wall(lt['end_ns'])} ({lt['duration_s']:,.1f} s of log time)",
    )
    row("messages", f"{info['messages']:,}")
    chans = info["channels"]
    if chans:
        w = max(len(t) for t in chans)
        row("channels", f"{len(chans)}")
        for topic, c in chans.items():
            trange = "" if c["first_t"] is None else f"  t {c['first_t']}..{c['last_t']}"
            lines.append(
                f"  {topic:<{w}}  {c['messages']:>8,} msgs  "
                f"{c['schema'] or '(no schema)'} [{c['encoding']}]{trange}"
            )
    meta = info["metadata"]
    row("metadata", str(len(meta)) if meta else "none")
    for name, values in meta.items():
        lines.append(f"  {name}:")
        for k, v in values.items():
            lines.append(f"    {k} = {_short(v)}")
    atts = info["attachments"]
    row("attachments", str(len(atts)) if atts else "none")
    for a in atts:
        lines.append(f"  {a['name']}  {a['media_type']}  {_bytes(a['bytes'])}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE.mcap", help="recordings to describe")
    parser.add_argument("--json", action="store_true", help="one JSON list on stdout")


def main(args: argparse.Namespace) -> int:
    status = 0
    infos: list[dict[str, Any]] = []
    for i, f in enumerate(args.files):
        try:
            info = inspect(f)
        except NotARecording as e:
            print(f"hqm info: {e}", file=sys.stderr)
            status = max(status, 2)
            continue
        except RecordingError as e:
            print(f"hqm info: {e}", file=sys.stderr)
            status = max(status, 1)
            continue
        if info["state"] == "damaged":
            status = max(status, 1)
        infos.append(info)
        if not args.json:
            if i:
                print()
            print(render(info))
    if args.json:
        print(json.dumps(infos, indent=2))
    return status
