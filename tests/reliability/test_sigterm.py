"""SIGTERM during load: every request the service had accepted before the signal (sent
and queued, or already being answered) completes with 200; requests sent after the signal
get 503 or a connection-level refusal; the process exits 0 within the drain timeout.

A request sent after the signal may also meet the end of the drain: once nothing is in
flight the listeners close, and a connection the kernel had queued but the service never
read is reset (the client sees ConnectionResetError, BrokenPipeError or RemoteDisconnected
while sending). Such a request was never accepted, so it counts as refused, like
ConnectionRefusedError; a request sent before the signal must still end in 200.

Each request uses a fresh connection (Connection: close), so "after the signal" is a new
connection, as a new client would make. Requests sent within GRACE s of the signal on
either side may go either way (the signal and the request race).
"""

from __future__ import annotations

import http.client
import json
import threading
import time

from conftest import REPORT, Service, request_body

CLIENTS = 6
DRAIN = 20
GRACE = 0.25
# How a connection the service never accepted ends, seen from the client.
REFUSED = ("ConnectionRefusedError", "ConnectionResetError", "BrokenPipeError", "RemoteDisconnected")
MEDIUM = dict(frames=196, stages=3, steps=50, samples=2)


def test_sigterm_drains_accepted_requests_and_refuses_new_ones():
    body = json.dumps(request_body(**MEDIUM)).encode()
    headers = {"Content-Type": "application/json", "Connection": "close"}
    records: list[tuple[float, float, object]] = []  # (sent, done, status or exception name)
    lock = threading.Lock()
    term_at = [None]
    stop = threading.Event()

    with Service("--max-batch", "4", drain=DRAIN, log_name="pmg-sigterm") as svc:
        status, resp = svc.post(json.loads(body), timeout=120)
        assert status == 200, resp

        def client() -> None:
            refused_after_term = 0
            while not stop.is_set():
                t0 = time.time()
                try:
                    conn = http.client.HTTPConnection("127.0.0.1", svc.http_port, timeout=DRAIN + 30)
                    conn.request("POST", "/v1/generate", body=body, headers=headers)
                    r = conn.getresponse()
                    r.read()
                    outcome: object = r.status
                    conn.close()
                except (OSError, http.client.HTTPException) as e:
                    outcome = type(e).__name__
                with lock:
                    records.append((t0, time.time(), outcome))
                if term_at[0] is not None and t0 > term_at[0] + GRACE and outcome != 200:
                    refused_after_term += 1
                    if refused_after_term >= 3:
                        return
                    time.sleep(0.1)

        threads = [threading.Thread(target=client) for _ in range(CLIENTS)]
        for t in threads:
            t.start()
        # Signal once several requests are in flight.
        deadline = time.time() + 30
        while svc.metrics().get("pmg_in_flight_requests", 0) < 3:
            assert time.time() < deadline, "the load never got 3 requests in flight"
            time.sleep(0.05)
        time.sleep(0.5)
        in_flight_at_term = svc.metrics().get("pmg_in_flight_requests", 0)
        term_at[0] = time.time()
        rc = svc.terminate(timeout=DRAIN + 10)
        exit_at = time.time()
        exit_s = exit_at - term_at[0]
        stop.set()
        for t in threads:
            t.join(timeout=DRAIN + 30)
        log_tail = svc.log_tail()

    t_term = term_at[0]
    before = [r for r in records if r[0] < t_term - GRACE]
    after = [r for r in records if r[0] > t_term + GRACE]
    spanning = [r for r in records if r[0] < t_term - GRACE and r[1] > t_term]
    during_drain = [r for r in after if r[0] < exit_at]

    def tally(rs):
        out: dict[str, int] = {}
        for r in rs:
            out[str(r[2])] = out.get(str(r[2]), 0) + 1
        return out

    REPORT["sigterm"] = {
        "in_flight_at_signal": in_flight_at_term, "exit_code": rc, "exit_s_after_signal": round(exit_s, 2),
        "drain_timeout_s": DRAIN, "before_signal": tally(before), "spanning_signal": tally(spanning),
        "after_signal": tally(after), "after_signal_while_draining": tally(during_drain),
    }
    assert rc == 0, f"pmg exited with {rc} after SIGTERM (None: still running after {DRAIN + 10} s)\n{log_tail}"
    assert exit_s <= DRAIN + 2, f"exit took {exit_s:.1f} s, drain timeout {DRAIN} s"
    assert spanning, "no accepted request was in flight at the signal: the test proves nothing"
    bad_before = [r for r in before if r[2] != 200]
    assert not bad_before, f"accepted requests that did not end in 200: {tally(bad_before)}\n{log_tail}"
    bad_after = [r for r in after if r[2] != 503 and r[2] not in REFUSED]
    assert not bad_after, f"requests after the signal got {tally(bad_after)} (want 503 or refused)"
    assert during_drain, "no request was tried after the signal while the service drained"
