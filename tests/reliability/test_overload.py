"""Overload: at 4x the service's capacity for ~15 s (concurrency 4 x (queue capacity +
max batch), every client sending its next request the moment it has an answer), the
service answers only 200 or 429 (with Retry-After): never a 5xx, never a dropped
connection. Its resident memory stays bounded: the peak under load is below
RSS_FACTOR x the idle RSS (measured after warm-up requests). Afterwards the gauges are
back to 0 and a normal request still succeeds.
"""

from __future__ import annotations

import http.client
import json
import os
import threading
import time

from conftest import REPORT, Service, request_body

QUEUE_CAPACITY = 4
MAX_BATCH = 2
CLIENTS = 4 * (QUEUE_CAPACITY + MAX_BATCH)
SECONDS = float(os.environ.get("PMG_OVERLOAD_SECONDS", "15"))
# The bound on the peak RSS under load, as a multiple of the idle RSS.
RSS_FACTOR = 1.5


def test_overload_answers_200_or_429_and_memory_stays_bounded():
    body = json.dumps(request_body(steps=20)).encode()
    headers = {"Content-Type": "application/json"}
    with Service("--queue-capacity", str(QUEUE_CAPACITY), "--max-batch", str(MAX_BATCH),
                 log_name="pmg-overload") as svc:
        for _ in range(3):  # warm: sessions, arenas, the tokenizer
            status, _ = svc.post(json.loads(body))
            assert status == 200
        time.sleep(0.5)
        idle_kb = svc.rss_kb()

        statuses: dict[int, int] = {}
        errors: list[str] = []
        no_retry_after = [0]
        lock = threading.Lock()
        stop = threading.Event()
        peak = [idle_kb]

        def client() -> None:
            conn = http.client.HTTPConnection("127.0.0.1", svc.http_port, timeout=60)
            while not stop.is_set():
                try:
                    conn.request("POST", "/v1/generate", body=body, headers=headers)
                    r = conn.getresponse()
                    r.read()
                    with lock:
                        statuses[r.status] = statuses.get(r.status, 0) + 1
                        if r.status == 429 and r.getheader("Retry-After") is None:
                            no_retry_after[0] += 1
                    if r.getheader("Connection", "").lower() == "close":
                        conn.close()
                except (OSError, http.client.HTTPException) as e:
                    with lock:
                        errors.append(f"{type(e).__name__}: {e}")
                    conn.close()
                    conn = http.client.HTTPConnection("127.0.0.1", svc.http_port, timeout=60)
            conn.close()

        def sampler() -> None:
            while not stop.is_set():
                peak[0] = max(peak[0], svc.rss_kb())
                time.sleep(0.05)

        threads = [threading.Thread(target=client) for _ in range(CLIENTS)] + [threading.Thread(target=sampler)]
        t0 = time.time()
        for t in threads:
            t.start()
        time.sleep(SECONDS)
        stop.set()
        for t in threads:
            t.join(timeout=90)
        elapsed = time.time() - t0

        # Back to idle: nothing queued or in flight.
        deadline = time.time() + 30
        while True:
            m = svc.metrics()
            if m.get("pmg_queue_depth", 0) == 0 and m.get("pmg_in_flight_requests", 0) == 0:
                break
            assert time.time() < deadline, f"gauges not back to 0: queue {m.get('pmg_queue_depth')}, " \
                                           f"in flight {m.get('pmg_in_flight_requests')}"
            time.sleep(0.2)
        time.sleep(0.5)
        after_kb = svc.rss_kb()
        status, resp = svc.post(json.loads(body))
        log_tail = svc.log_tail()

    REPORT["overload"] = {
        "clients": CLIENTS, "queue_capacity": QUEUE_CAPACITY, "max_batch": MAX_BATCH, "seconds": round(elapsed, 1),
        "statuses": {str(k): v for k, v in sorted(statuses.items())}, "connection_errors": len(errors),
        "rss_idle_mb": round(idle_kb / 1024, 1), "rss_peak_mb": round(peak[0] / 1024, 1),
        "rss_after_mb": round(after_kb / 1024, 1), "peak_over_idle": round(peak[0] / idle_kb, 3),
        "rss_factor_bound": RSS_FACTOR,
    }
    assert not errors, f"{len(errors)} connection errors, first: {errors[:3]}"
    assert set(statuses) <= {200, 429}, f"answers other than 200/429: {statuses}\n{log_tail}"
    assert statuses.get(200, 0) > 0, f"nothing succeeded under load: {statuses}"
    assert statuses.get(429, 0) > 0, f"the load never filled the queue (no 429): {statuses}"
    assert no_retry_after[0] == 0, f"{no_retry_after[0]} 429 answers without Retry-After"
    assert peak[0] < RSS_FACTOR * idle_kb, \
        f"RSS peak {peak[0]} kB >= {RSS_FACTOR} x idle {idle_kb} kB"
    assert status == 200, f"a normal request after the overload: {status} {resp}"
