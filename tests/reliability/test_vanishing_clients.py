"""Vanishing clients: many clients send a long request and close the socket before the
answer (half with a normal close, half with a reset). The service must notice and drop
their jobs: pmg_queue_depth, pmg_in_flight_requests (and pmg_engine_jobs where the
service has it) go back to 0 well before the jobs could have finished, and
pmg_cancelled_jobs_total moves by at least one per client. Then a normal request works.
"""

from __future__ import annotations

import json
import socket
import struct
import time

from conftest import REPORT, Service, request_body, series

CLIENTS = 12
# Long: every frame but two generated, many stages and steps, several samples.
LONG = dict(frames=196, stages=8, steps=50, samples=4)


def raw_request(port: int, body: bytes) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    head = (f"POST /v1/generate HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()
    s.sendall(head + body)
    return s


def wait_for(svc: Service, pred, seconds: float) -> tuple[bool, dict, float]:
    t0 = time.time()
    while True:
        m = svc.metrics()
        if pred(m):
            return True, m, time.time() - t0
        if time.time() - t0 > seconds:
            return False, m, time.time() - t0
        time.sleep(0.05)


def test_clients_that_go_away_leave_no_job_behind():
    long_body = request_body(**LONG)
    with Service(log_name="pmg-vanish") as svc:
        # How long one long request takes alone: the jobs below must be gone much sooner.
        t0 = time.time()
        status, resp = svc.post(long_body, timeout=300)
        solo_s = time.time() - t0
        assert status == 200, resp
        m0 = svc.metrics()
        has_engine_jobs = "pmg_engine_jobs" in m0

        data = json.dumps(long_body).encode()
        socks = [raw_request(svc.http_port, data) for _ in range(CLIENTS)]
        ok, m_busy, _ = wait_for(svc, lambda m: m.get("pmg_in_flight_requests", 0) >= CLIENTS, 10)
        assert ok, f"the requests never got in flight: {m_busy.get('pmg_in_flight_requests')}"
        time.sleep(0.3)  # let the engine start on them
        for i, s in enumerate(socks):
            if i % 2:  # reset instead of a normal close
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            s.close()
        t_closed = time.time()

        def idle(m):
            return (m.get("pmg_queue_depth", 0) == 0 and m.get("pmg_in_flight_requests", 0) == 0
                    and m.get("pmg_engine_jobs", 0) == 0)

        ok, m1, _ = wait_for(svc, idle, max(10.0, 3 * solo_s))
        clear_s = time.time() - t_closed
        cancelled = m1.get("pmg_cancelled_jobs_total", 0) - m0.get("pmg_cancelled_jobs_total", 0)
        key = series("pmg_requests_total", protocol="http", outcome="cancelled")
        cancelled_requests = m1.get(key, 0) - m0.get(key, 0)
        status2, resp2 = svc.post(request_body(), timeout=60)
        log_tail = svc.log_tail()

    REPORT["vanishing_clients"] = {
        "clients": CLIENTS, "long_request": LONG, "solo_long_request_s": round(solo_s, 2),
        "seconds_to_idle_after_close": round(clear_s, 2), "cancelled_jobs": cancelled,
        "cancelled_requests": cancelled_requests, "pmg_engine_jobs_present": has_engine_jobs,
        "busy": {k: m_busy.get(k) for k in ("pmg_in_flight_requests", "pmg_queue_depth", "pmg_engine_jobs")},
    }
    assert ok, (f"jobs left behind {clear_s:.1f} s after the clients went away: queue {m1.get('pmg_queue_depth')}, "
                f"in flight {m1.get('pmg_in_flight_requests')}, engine jobs {m1.get('pmg_engine_jobs')}\n{log_tail}")
    assert cancelled >= CLIENTS, f"pmg_cancelled_jobs_total moved by {cancelled}, expected >= {CLIENTS}"
    assert cancelled_requests == CLIENTS, \
        f'pmg_requests_total{{outcome="cancelled"}} moved by {cancelled_requests}, expected {CLIENTS}'
    # The jobs go at the engine's next step; running them (CLIENTS of them, max-batch 8 at a
    # time, each about as long as the solo one) would take well over a solo request's time.
    assert clear_s < max(1.0, 0.5 * solo_s), \
        f"idle only {clear_s:.1f} s after the close (one request alone: {solo_s:.1f} s)"
    assert status2 == 200, f"a normal request afterwards: {status2} {resp2}"
