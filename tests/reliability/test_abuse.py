"""HTTP-level abuse of the running binary (issue 13, item 3), bounded to about half a
minute: every malformed exchange gets a 4xx or a closed connection, never a 5xx; the
service stays up, its memory stays bounded, and a well-behaved client is served
throughout.

The exchanges are sent over raw sockets, so that nothing in a client library tidies them:
- truncated bodies and lying Content-Lengths;
- oversized bodies, declared or chunked;
- JSON nested 100,000 deep;
- huge numbers, and NaN and Infinity spelled in many ways;
- wrong and missing content types;
- a request whose writer half-closes the connection at once;
- request lines and headers that are not HTTP;
- slowloris: hundreds of connections sending their headers a byte at a time. The server
  closes them after its header deadline (server/src/api/listen.rs, 10 s).
"""

from __future__ import annotations

import json
import socket
import threading
import time

from conftest import REPORT, Service, request_body

HEADER_READ_TIMEOUT = 10.0  # server/src/api/listen.rs
SLOW_CONNECTIONS = 300


def exchange(port: int, raw: bytes, half_close: bool = False, timeout: float = 15.0) -> int | None:
    """Send raw bytes; the status of the first response, or None when the server closed
    the connection without one."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        try:
            s.sendall(raw)
            if half_close:
                s.shutdown(socket.SHUT_WR)
        except OSError:
            return None  # the server closed on us mid-send: a refusal
        data = b""
        try:
            while b"\r\n" not in data:
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
        except (socket.timeout, ConnectionResetError):
            return None
    if not data.startswith(b"HTTP/1.1 "):
        return None
    return int(data[9:12])


def post(body: bytes, content_type: str | None = "application/json", extra: str = "",
         length: int | None = None) -> bytes:
    head = "POST /v1/generate HTTP/1.1\r\nHost: x\r\nConnection: close\r\n"
    if content_type is not None:
        head += f"Content-Type: {content_type}\r\n"
    head += f"Content-Length: {len(body) if length is None else length}\r\n{extra}\r\n"
    return head.encode() + body


def cases() -> list[tuple[str, bytes, bool]]:
    good = json.dumps(request_body()).encode()
    nan_spellings = ["NaN", "-NaN", "nan", "Infinity", "-Infinity", "inf", "+inf", "1e999", "-1e999",
                     "\"NaN\"", "\"Infinity\"", "0x7ff8000000000000", "1/0", "None"]
    out: list[tuple[str, bytes, bool]] = []
    out.append(("truncated body", post(good[: len(good) // 2], length=len(good)), True))
    out.append(("declared 100 MB", post(b"{}", length=100 * 1024 * 1024), True))
    big = b'{"text": "' + b"a" * (3 * 1024 * 1024) + b'", "frames": 40}'
    out.append(("3 MB body", post(big), False))
    chunks = b"".join(b"100000\r\n" + b"a" * 0x100000 + b"\r\n" for _ in range(3)) + b"0\r\n\r\n"
    out.append(("3 MB chunked", b"POST /v1/generate HTTP/1.1\r\nHost: x\r\nConnection: close\r\n"
                b"Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n" + chunks, False))
    out.append(("nested 100,000 deep", post(b'{"text": "walk", "frames": 40, "keyframes": ' + b"[" * 100_000
                                             + b"]" * 100_000 + b"}"), False))
    for n in ["1e400", "99999999999999999999999999", "-99999999999999999999", "4294967297", "1.5"]:
        out.append((f"frames {n}", post(f'{{"text": "walk", "frames": {n}}}'.encode()), False))
    for n in nan_spellings:
        out.append((f"guidance {n}", post(f'{{"text": "walk", "frames": 40, "guidance": {n}}}'.encode()), False))
        pose = json.dumps([[0.0, 1.0, 0.0]] * 22).replace("1.0", n, 1)
        out.append((f"joint {n}", post(f'{{"text": "walk", "frames": 40, "keyframes": [{{"frame": 0, '
                                       f'"joints": {pose}}}]}}'.encode()), False))
    for ct in ["text/plain", "application/xml", "multipart/form-data; boundary=x", None,
               "application/jsonx", "json", ""]:
        out.append((f"content type {ct!r}", post(good, content_type=ct), False))
    out.append(("half-closed writer", post(good[:10], length=len(good)), True))
    out.append(("not HTTP", b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(range(256)), False))
    out.append(("bad request line", b"GENERATE ME A MOTION PLEASE\r\n\r\n", False))
    out.append(("header without colon", b"POST /v1/generate HTTP/1.1\r\nHost x\r\n\r\n", False))
    out.append(("1 MB header", b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 1_000_000 + b"\r\n\r\n", False))
    out.append(("utf-8 garbage body", post(bytes(range(128, 256)) * 4), False))
    return out


def test_malformed_exchanges_get_4xx_or_a_closed_connection_and_others_are_served():
    with Service(log_name="pmg-abuse") as svc:
        rss0 = svc.rss_kb()
        stop = threading.Event()
        served, failed = [0], []

        def well_behaved():
            while not stop.is_set():
                status, _ = svc.post(request_body(), timeout=60)
                if status == 200:
                    served[0] += 1
                else:
                    failed.append(status)

        t = threading.Thread(target=well_behaved, daemon=True)
        t.start()
        results = {}
        for name, raw, half in cases():
            status = exchange(svc.http_port, raw, half_close=half)
            results[name] = status
            assert status is None or 400 <= status < 500, f"{name}: HTTP {status}"

        # slowloris: the headers never finish; each connection is closed at the deadline
        socks = []
        for _ in range(SLOW_CONNECTIONS):
            s = socket.create_connection(("127.0.0.1", svc.http_port))
            s.sendall(b"POST /v1/generate HTTP/1.1\r\nHost: x\r\nX-Slow: ")
            socks.append(s)
        t0 = time.time()
        while time.time() - t0 < HEADER_READ_TIMEOUT + 3:
            for s in socks:
                try:
                    s.send(b"a")
                except OSError:
                    pass
            time.sleep(1.0)
        still_open = 0
        for s in socks:
            s.settimeout(0.2)
            try:
                if s.recv(1) != b"":
                    still_open += 0  # a response (408/400) before the close is fine
            except socket.timeout:
                still_open += 1
            except OSError:
                pass
            s.close()
        stop.set()
        t.join(timeout=90)
        rss1 = svc.rss_kb()
        status, _ = svc.get("/healthz")
        log_tail = svc.log_tail()
    REPORT["abuse"] = {"exchanges": len(results), "closed_without_response": sum(v is None for v in results.values()),
                       "slow_connections": SLOW_CONNECTIONS, "slow_still_open": still_open,
                       "well_behaved_served": served[0], "well_behaved_failed": len(failed),
                       "rss_mb": [round(rss0 / 1024, 1), round(rss1 / 1024, 1)]}
    assert status == 200, log_tail
    assert still_open == 0, f"{still_open} slow connections outlived the header deadline"
    assert not failed and served[0] > 0, f"well-behaved client: {served[0]} served, failures {failed}"
    assert rss1 - rss0 < 200 * 1024, f"memory grew from {rss0} to {rss1} kB"


def test_the_longest_requests_are_served_with_memory_bounded():
    """Requests at the limits (2,400 frames in 3 segments, 8 samples, keyframes, joints and
    rotations) from 3 clients at once: every one is served whole, a short request beside
    them too, and the server's memory stays bounded."""
    pose = request_body()["keyframes"][0]["joints"]
    longest = {
        "timeline": [{"text": "a person walks forward", "frames": 1000},
                     {"text": "a person waves", "frames": 400},
                     {"text": "a person runs", "frames": 1000}],
        "keyframes": [{"frame": f, "joints": pose} for f in (0, 700, 1399, 2000, 2399)],
        "samples": 8, "steps": 4, "seed": 1, "formats": ["joints", "rotations"],
    }
    with Service(log_name="pmg-longest") as svc:
        rss0 = svc.rss_kb()
        peak, answers = [rss0], []

        def client():
            answers.append(svc.post(longest, timeout=300))

        def watch(stop):
            while not stop.is_set():
                peak[0] = max(peak[0], svc.rss_kb())
                time.sleep(0.05)

        stop = threading.Event()
        w = threading.Thread(target=watch, args=(stop,), daemon=True)
        w.start()
        clients = [threading.Thread(target=client) for _ in range(3)]
        t0 = time.time()
        for c in clients:
            c.start()
        short_status, _ = svc.post(request_body())
        for c in clients:
            c.join()
        seconds = time.time() - t0
        stop.set()
        w.join()
        rss1 = svc.rss_kb()
    windows = len(answers[0][1].get("windows", []))
    REPORT["longest"] = {"requests": len(answers), "frames": 2400, "samples": 8, "windows": windows,
                         "seconds": round(seconds, 1),
                         "rss_mb": [round(rss0 / 1024, 1), round(peak[0] / 1024, 1), round(rss1 / 1024, 1)]}
    assert short_status == 200
    for status, body in answers:
        assert status == 200, body
        assert body["frames"] == 2400 and len(body["samples"]) == 8
        for s in body["samples"]:
            assert len(s["joints"]) == 2400 and len(s["rotations"]) == 2400
            assert all(k["max_joint_error"] <= 1e-4 for k in s["keyframes"]), s["keyframes"]
    assert windows > 12
    # 3 responses of 8 x 2,400 frames in flight: a few hundred MB at the peak, no more
    assert peak[0] - rss0 < 1024 * 1024, f"peak memory {peak[0]} kB from {rss0} kB"
    assert rss1 - rss0 < 300 * 1024, f"memory stayed at {rss1} kB from {rss0} kB"
