"""Loopback unless told otherwise, also with a zenoh config file (issue 16, point 4).

Every verb that opens zenoh runs as a real process; while it runs, every socket it holds is
listed (psutil, polled until the process ends). No TCP listener and no UDP socket may sit on
an address other than loopback — none of zenoh's ``tcp/[::]:0`` default, no multicast
scouting on 224.0.0.224:7446 — with no flags, with a config file that names no endpoints,
and with a TLS-only file (which must not open plain TCP at all). A file that asks for
``0.0.0.0`` gets it: the listing sees it (the check is not blind).
"""

from __future__ import annotations

import ipaddress
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from hqm_twin.bus import session as bus

HQM = [sys.executable, "-m", "hqm_twin.cli"]


def _sockets(proc: subprocess.Popen, *, until_exit_s: float, stop_after_s: float | None) -> set:
    """Every inet socket (type, ip, port, status) the process held, polled until it exits."""
    seen: set[tuple[str, str, int, str]] = set()
    p = psutil.Process(proc.pid)
    t0 = time.monotonic()
    deadline = t0 + until_exit_s
    stopped = False
    while proc.poll() is None:
        try:
            for c in p.net_connections(kind="inet"):
                if c.laddr:
                    kind = "tcp" if c.type == 1 else "udp"
                    if kind == "tcp" and c.status != psutil.CONN_LISTEN:
                        continue  # outgoing and accepted connections: not a listener
                    seen.add((kind, c.laddr.ip, c.laddr.port, c.status))
        except (psutil.NoSuchProcess, psutil.ZombieProcess):
            break
        now = time.monotonic()
        if stop_after_s is not None and not stopped and now - t0 >= stop_after_s:
            proc.send_signal(signal.SIGTERM)
            stopped = True
        if now > deadline:
            proc.kill()
            pytest.fail(f"{proc.args} did not end")
        try:
            proc.wait(0.05)
        except subprocess.TimeoutExpired:
            pass
    return seen


def _non_loopback(seen: set) -> list:
    return [s for s in seen if not ipaddress.ip_address(s[1]).is_loopback]


VERBS = {
    "twin": ["twin", "--duration", "3"],
    "record": ["record", "--out", "{tmp}/x.mcap", "--duration", "3"],
    "publish": ["publish", "--synthetic", "1", "--duration", "3", "--realtime", "1"],
    "view": ["view", "--live", "--save", "{tmp}/x.rrd", "--duration", "3"],
    "router": ["router"],
}

FILES = {
    "none": None,
    "empty": "{}\n",
    "unrelated": "{ transport: { link: { tx: { lease: 10000 } } }, timestamping: {} }\n",
    "tls_only": '{ connect: { endpoints: ["tls/127.0.0.1:{port}"] } }\n',
}


def _run(verb: str, file_key: str, tmp_path: Path) -> tuple[set, int, str]:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in VERBS[verb]]
    text = FILES[file_key]
    if text is not None:
        cfg = tmp_path / f"{file_key}.json5"
        cfg.write_text(text.replace("{port}", str(bus.free_port())))
        argv += ["--zenoh-config", str(cfg)]
    env = {**os.environ, "CI": "1"}
    proc = subprocess.Popen(
        HQM + argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=tmp_path
    )
    try:
        seen = _sockets(proc, until_exit_s=60, stop_after_s=3 if verb == "router" else None)
    finally:
        out = proc.communicate(timeout=30)[0].decode(errors="replace")
    return seen, proc.returncode, out


@pytest.mark.parametrize("file_key", list(FILES))
@pytest.mark.parametrize("verb", list(VERBS))
def test_every_socket_is_on_loopback(verb: str, file_key: str, tmp_path: Path) -> None:
    needs_7447 = verb == "router" and file_key != "tls_only"
    if needs_7447 and not bus.port_free("127.0.0.1", bus.DEFAULT_PORT):
        pytest.skip("another process holds 127.0.0.1:7447 (the router's default port)")
    seen, status, out = _run(verb, file_key, tmp_path)
    assert status in (0, 1, 130, -signal.SIGTERM), out  # ended by itself or by SIGTERM
    assert "Traceback" not in out, out
    assert not _non_loopback(seen), (seen, out)
    if file_key == "tls_only":
        assert not [s for s in seen if s[0] == "tcp"], ("plain TCP opened by a TLS file", seen)
    elif verb in ("twin", "router"):
        assert any(s[0] == "tcp" for s in seen), ("no listener seen: the listing is blind", seen)


def test_an_explicit_wildcard_is_honoured_and_seen(tmp_path: Path) -> None:
    port = bus.free_port()
    cfg = tmp_path / "wild.json5"
    cfg.write_text(f'{{ listen: {{ endpoints: ["tcp/0.0.0.0:{port}"] }} }}\n')
    proc = subprocess.Popen(
        [*HQM, "twin", "--duration", "3", "--zenoh-config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env={**os.environ, "CI": "1"},
    )
    seen = _sockets(proc, until_exit_s=60, stop_after_s=None)
    proc.communicate(timeout=30)
    assert ("tcp", "0.0.0.0", port, psutil.CONN_LISTEN) in seen
    assert not [s for s in seen if s[0] == "udp"], seen  # still no multicast scouting
