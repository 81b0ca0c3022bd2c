#!/usr/bin/env python3
"""Throughput and latency of the pmg service, and its single-request latency against the
Python reference sampler on the same bundle. Standard library + numpy only (the Python
reference itself runs in a subprocess: bench/reference.py, in the models/ environment).

What one run measures (docs/performance.md explains the method):

1. Load points: for batching on (the server's default --max-batch) and off (--max-batch 1),
   at each concurrency (1, 4, 16, 32 by default), a fresh `pmg serve` and a closed-loop
   HTTP load: C client threads, each sending its next POST /v1/generate as soon as the
   last one returned (one keep-alive connection per thread). The measured window starts
   after the warm-up time and once every client has had one answer; completions inside the
   window count. Per point: requests/s, frames/s, latency p50/p95/p99 (client side), mean
   batch size and the ONNX Runtime busy fraction (from /metrics, diffed across the window).
2. Engine workers: the old default (`--workers 1 --threads 1`, one engine thread) against
   the new one (no flags: one worker per core available, one intra-op thread each), at the
   same concurrencies, on a text-only request of 120 frames (--workers-frames), as load
   points like those of 1. Per point also the throughput over C = 1's of the same setting.
3. Single request: the service (fresh start, one client, requests one after another)
   against pmg.sampler.generate_bundle (ONNX Runtime + diffusers UniPC) on the same bundle,
   text, frames, keyframes, stages, steps, guidance and ORT intra-op thread count.
4. ORT share: for the service, (text encoder + FSD + denoiser call histograms) / request
   duration histogram, with (text + stage times of the responses) / the same as an upper
   bound; for Python, the time inside InferenceSession.run over the generate_bundle call.

Everything is repeated --rounds times (3), interleaved: at each concurrency the two points
compared (batching on and off; the new and the old default) run back to back, in
alternating order, and the single-request rounds alternate service and Python. Every figure
is also given as a ratio against a baseline of the same run, paired within a round: batching
on over off and new default over old at each concurrency, Python over Rust.

    bench/run.sh                                  # tiny bundle, ~9 min on 2 cores
    bench/run.sh --bundle models/bundles/default  # the real model, ~10 min
    bench/run.sh --bundle models/bundles/default --skip-batching --skip-python --skip-int8
                                                  # the engine-workers comparison alone, ~5 min
    bench/run.sh --smoke --out /tmp/bench         # CI: ~30 s, fails on any non-200
"""

from __future__ import annotations

import argparse
import datetime as dt
import http.client
import json
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REQUEST = ROOT / "loadtest" / "request.json"

# Histograms whose sum is time spent in ONNX Runtime calls: one per graph.
ORT_HISTOGRAMS = ("pmg_text_encode_duration_seconds", "pmg_fsd_duration_seconds", "pmg_step_duration_seconds")


def log(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------
# the machine
# ------------------------------------------------------------------------------------------


def machine_info() -> dict:
    info = {"nproc": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            k, _, v = line.partition(":")
            if k.strip() in ("Model name", "CPU(s)", "Thread(s) per core", "Core(s) per socket",
                             "Hypervisor vendor", "L2 cache", "L3 cache"):
                info[k.strip()] = v.strip()
        flags = next((ln.split(":", 1)[1].split() for ln in out.splitlines() if ln.startswith("Flags")), [])
        info["isa"] = [f for f in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8", "amx_bf16")
                       if f in flags]
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        mem = Path("/proc/meminfo").read_text().split("\n", 1)[0]
        info["mem_total_kb"] = int(mem.split()[1])
    except (OSError, IndexError, ValueError):
        pass
    return info


def machine_state() -> dict:
    """What else is running now: the load average and whether a training run is going."""
    state = {"loadavg": list(os.getloadavg())}
    try:
        out = subprocess.run(["pgrep", "-f", "pmg-train"], capture_output=True, text=True).stdout.split()
        state["training_running"] = bool([p for p in out if int(p) != os.getpid()])
    except OSError:
        state["training_running"] = None
    try:  # a Rust build on the side (another developer's) takes CPU too
        out = subprocess.run(["pgrep", "-x", "rustc|cargo"], capture_output=True, text=True).stdout.split()
        state["rust_build_running"] = bool(out)
    except OSError:
        state["rust_build_running"] = None
    return state


def sha256(path: str) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def git_state() -> dict:
    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--", "server"))}


# ------------------------------------------------------------------------------------------
# the service
# ------------------------------------------------------------------------------------------


def default_ort() -> str:
    env = os.environ.get("ORT_DYLIB_PATH")
    if env:
        return env
    libs = sorted(ROOT.glob("models/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.*"))
    if not libs:
        sys.exit("bench: no ONNX Runtime library: set ORT_DYLIB_PATH (or run scripts/python-env.sh)")
    return str(libs[0])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_metrics(text: str) -> dict[str, float]:
    """Prometheus text -> {series name: value summed over every label set}."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        m = re.match(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})?\s+(\S+)", line)
        if not m:
            continue
        try:
            v = float(m.group(3))
        except ValueError:
            continue
        out[m.group(1)] = out.get(m.group(1), 0.0) + v
    return out


class Server:
    """One `pmg serve` on free local ports; stopped with SIGTERM (then SIGKILL)."""

    def __init__(self, bin_path: str, bundle: str, ort: str, threads: int | None, max_batch: int | None,
                 queue_capacity: int | None, log_path: Path, drain: int = 5, int8: bool = False,
                 workers: int | None = None, no_stage_cache: bool = False):
        """`None` for threads, max_batch, queue_capacity or workers: the server's default."""
        self.http_port, self.grpc_port = free_port(), free_port()
        while self.grpc_port == self.http_port:
            self.grpc_port = free_port()
        cmd = [bin_path, "serve", "--bundle", bundle, "--host", "127.0.0.1", "--port", str(self.http_port),
               "--grpc-port", str(self.grpc_port), "--ort-dylib", ort, "--drain-timeout", str(drain)]
        if threads is not None:
            cmd += ["--threads", str(threads)]
        if workers is not None:
            cmd += ["--workers", str(workers)]
        if max_batch is not None:
            cmd += ["--max-batch", str(max_batch)]
        if queue_capacity is not None:
            cmd += ["--queue-capacity", str(queue_capacity)]
        if int8:
            cmd += ["--int8"]
        if no_stage_cache:
            cmd += ["--no-stage-cache"]
        self.cmd = cmd
        self.drain = drain
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        self.base = f"http://127.0.0.1:{self.http_port}"

    def __enter__(self) -> "Server":
        self.log = open(self.log_path, "w")
        # Only the flags configure it: no PMG_* setting of the caller's (an API key, say) leaks in.
        env = {k: v for k, v in os.environ.items() if not k.startswith("PMG_")}
        self.proc = subprocess.Popen(self.cmd, stdout=self.log, stderr=subprocess.STDOUT, env=env)
        deadline = time.time() + 180
        while True:
            if self.proc.poll() is not None:
                self.log.flush()
                tail = self.log_path.read_text()[-3000:]
                raise RuntimeError(f"pmg serve exited with {self.proc.returncode} before it was ready:\n{tail}")
            try:
                with urllib.request.urlopen(self.base + "/readyz", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.time() > deadline:
                self.stop()
                raise RuntimeError("pmg serve not ready after 180 s")
            time.sleep(0.1)
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=self.drain + 15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode

    def get(self, path: str) -> bytes:
        with urllib.request.urlopen(self.base + path, timeout=30) as r:
            return r.read()

    def metrics(self) -> dict[str, float]:
        return parse_metrics(self.get("/metrics").decode())

    def model(self) -> dict:
        return json.loads(self.get("/v1/model"))

    def rss_kb(self) -> int | None:
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
        except OSError:
            return None
        return None


def server_default(bin_path: str, flag: str):
    """A `pmg serve` flag's default, read from its --help ("[default: N]")."""
    try:
        text = subprocess.run([bin_path, "serve", "--help"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return "default"
    # the flag's own help block: up to the next line that starts an option
    m = re.search(rf"--{re.escape(flag)} <[A-Z_]+>(.*?)(?=\n\s*-|\Z)", text, re.S)
    m = m and re.search(r"\[default: ([^\]]+)\]", m.group(1))
    if not m:
        return "default"
    v = m.group(1)
    return int(v) if v.isdigit() else v


def ort_seconds(m: dict[str, float]) -> float:
    return sum(m.get(n + "_sum", 0.0) for n in ORT_HISTOGRAMS)


def metric_delta(a: dict[str, float], b: dict[str, float]) -> dict:
    d = {k: b.get(k, 0.0) - a.get(k, 0.0) for k in set(a) | set(b)}
    batches = d.get("pmg_batch_size_count", 0.0)
    req_n = d.get("pmg_request_duration_seconds_count", 0.0)
    return {
        "ort_seconds": ort_seconds(b) - ort_seconds(a),
        "text_encode_seconds": d.get("pmg_text_encode_duration_seconds_sum", 0.0),
        "step_seconds": d.get("pmg_step_duration_seconds_sum", 0.0),
        "request_seconds": d.get("pmg_request_duration_seconds_sum", 0.0),
        "requests": req_n,
        "denoiser_calls": batches,
        "mean_batch": (d.get("pmg_batch_size_sum", 0.0) / batches) if batches else None,
    }


# ------------------------------------------------------------------------------------------
# the load generator
# ------------------------------------------------------------------------------------------


def pct(values, q) -> float | None:
    return float(np.percentile(np.asarray(values, float), q)) if len(values) else None


def closed_loop(server: Server, body: bytes, concurrency: int, warmup: float, duration: float,
                timeout: float) -> dict:
    """C threads, each with one keep-alive connection, each sending its next request as soon
    as the last one came back. The window opens after `warmup` s and once every client has
    had an answer; it lasts `duration` s. /metrics is read at both ends of the window."""
    results: list[tuple] = []  # (t_start, t_end, status, server_total_ms, frames)
    lock = threading.Lock()
    answered = [0] * concurrency
    stop = threading.Event()
    headers = {"Content-Type": "application/json", "Connection": "keep-alive"}

    def worker(i: int) -> None:
        conn = http.client.HTTPConnection("127.0.0.1", server.http_port, timeout=timeout)
        while not stop.is_set():
            t0 = time.perf_counter()
            total_ms = frames = None
            try:
                conn.request("POST", "/v1/generate", body=body, headers=headers)
                r = conn.getresponse()
                data = r.read()
                status = r.status
                if status == 200:
                    obj = json.loads(data)
                    total_ms = obj["timings"]["total_ms"]
                    frames = obj["frames"] * len(obj["samples"])
            except (OSError, http.client.HTTPException) as e:
                status = type(e).__name__
                conn.close()
                conn = http.client.HTTPConnection("127.0.0.1", server.http_port, timeout=timeout)
                if stop.is_set():
                    break
            t1 = time.perf_counter()
            with lock:
                results.append((t0, t1, status, total_ms, frames))
            answered[i] += 1
        conn.close()

    threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(concurrency)]
    t_begin = time.perf_counter()
    for t in threads:
        t.start()
    limit = t_begin + warmup + max(60.0, 4 * duration)
    while (time.perf_counter() < t_begin + warmup or min(answered) == 0) and time.perf_counter() < limit:
        time.sleep(0.02)
    m0 = server.metrics()
    w0 = time.perf_counter()
    time.sleep(duration)
    m1 = server.metrics()
    w1 = time.perf_counter()
    stop.set()
    with lock:
        window = [r for r in results if w0 <= r[1] < w1]
    ok = [r for r in window if r[2] == 200]
    lat = [(r[1] - r[0]) * 1e3 for r in ok]
    statuses: dict[str, int] = {}
    for r in window:
        statuses[str(r[2])] = statuses.get(str(r[2]), 0) + 1
    span = w1 - w0
    delta = metric_delta(m0, m1)
    return {
        "concurrency": concurrency,
        "window_s": round(span, 3),
        "warmup_s": round(w0 - t_begin, 3),
        "completed": len(window),
        "ok": len(ok),
        "statuses": statuses,
        "requests_per_s": len(ok) / span,
        "frames_per_s": sum(r[4] for r in ok) / span,
        "latency_ms": {"p50": pct(lat, 50), "p90": pct(lat, 90), "p95": pct(lat, 95), "p99": pct(lat, 99),
                       "mean": float(np.mean(lat)) if lat else None,
                       "max": float(np.max(lat)) if lat else None},
        "server_total_ms_p50": pct([r[3] for r in ok], 50),
        "mean_batch": delta["mean_batch"],
        # Engine time inside ONNX Runtime over wall time of the window, summed over the
        # engine's workers (so at most their number; load_points adds it per worker).
        "ort_busy_fraction": delta["ort_seconds"] / span,
        "metrics_delta": delta,
    }


def single_requests(server: Server, body: bytes, warmup: int, reps: int, timeout: float) -> dict:
    """One client, `reps` requests one after another (after `warmup` unmeasured ones)."""
    conn = http.client.HTTPConnection("127.0.0.1", server.http_port, timeout=timeout)
    headers = {"Content-Type": "application/json"}

    def one() -> tuple[float, dict]:
        t0 = time.perf_counter()
        conn.request("POST", "/v1/generate", body=body, headers=headers)
        r = conn.getresponse()
        data = r.read()
        t1 = time.perf_counter()
        if r.status != 200:
            raise RuntimeError(f"POST /v1/generate: {r.status} {data[:500]!r}")
        return (t1 - t0) * 1e3, json.loads(data)

    # The motion itself, for comparing variants (the same body and seed every time).
    joints = one()[1]["samples"][0]["joints"]
    for _ in range(warmup - 1):
        one()
    m0 = server.metrics()
    lat, server_ms, engine_ms = [], [], []
    for _ in range(reps):
        ms, answer = one()
        timings = answer["timings"]
        lat.append(ms)
        server_ms.append(timings["total_ms"])
        # The engine's time on the request: text encoding and every stage (FSD, denoiser
        # steps, UniPC arithmetic, slot packing), from the response's timings.
        engine_ms.append(timings["text_ms"] + sum(timings["stage_ms"]))
    m1 = server.metrics()
    conn.close()
    d = metric_delta(m0, m1)
    req_ms = d["request_seconds"] * 1e3 / reps if reps else None
    return {
        "reps": reps,
        "joints": joints,
        "latencies_ms": lat,
        "latency_ms": {"p50": pct(lat, 50), "mean": float(np.mean(lat)), "min": float(np.min(lat)),
                       "p95": pct(lat, 95)},
        "server_total_ms": {"p50": pct(server_ms, 50), "mean": float(np.mean(server_ms))},
        "ort_ms_per_request": d["ort_seconds"] * 1e3 / reps,
        # ONNX Runtime time (text encoder + FSD + denoiser calls) over the server's request
        # duration histogram.
        "ort_share": d["ort_seconds"] / d["request_seconds"] if d["request_seconds"] else None,
        # Text + all stage time (so FSD too, but also the UniPC arithmetic and packing, which
        # are not ORT) over the same: an upper bound.
        "engine_ms_per_request": float(np.mean(engine_ms)),
        "request_ms_per_request": req_ms,
        "ort_share_upper": (float(np.mean(engine_ms)) / req_ms) if req_ms else None,
        "metrics_delta": d,
    }


# ------------------------------------------------------------------------------------------
# the run
# ------------------------------------------------------------------------------------------


def ratio(a, b):
    return (a / b) if (a is not None and b) else None


def median(values):
    vals = [v for v in values if v is not None]
    return float(np.median(vals)) if vals else None


def fmt(v, nd=1):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def spread(values, nd=2) -> str:
    vals = [v for v in values if v is not None]
    if len(vals) < 2:
        return ""
    return f" ({fmt(min(vals), nd)}-{fmt(max(vals), nd)})"


def aggregate_points(raw: list[dict], modes: list[str]) -> list[dict]:
    """Rounds of one (mode, concurrency) -> one row: the median of each figure; rows in the
    order of `modes`, then by concurrency."""
    rows = []
    keys = sorted({(modes.index(p["mode"]), p["concurrency"]) for p in raw})
    for m, c in keys:
        ps = [p for p in raw if p["mode"] == modes[m] and p["concurrency"] == c]
        statuses: dict[str, int] = {}
        for p in ps:
            for k, v in p["statuses"].items():
                statuses[k] = statuses.get(k, 0) + v
        rows.append({
            "mode": ps[0]["mode"], "max_batch": ps[0]["max_batch"], "workers": ps[0].get("workers"),
            "concurrency": c, "rounds": len(ps),
            "requests_per_s": median(p["requests_per_s"] for p in ps),
            "requests_per_s_rounds": [p["requests_per_s"] for p in ps],
            "frames_per_s": median(p["frames_per_s"] for p in ps),
            "latency_ms": {q: median(p["latency_ms"][q] for p in ps) for q in ("p50", "p95", "p99", "mean")},
            "mean_batch": median(p["mean_batch"] for p in ps),
            "ort_busy_fraction": median(p["ort_busy_fraction"] for p in ps),
            "ort_busy_per_worker": median(p.get("ort_busy_per_worker") for p in ps),
            "ok": sum(p["ok"] for p in ps), "statuses": statuses,
        })
    return rows


def load_points(modes: list[tuple[str, dict]], conc: list[int], rounds: int, body: bytes, args, log_name: str,
                make_server) -> tuple[list[dict], dict[int, list[dict]]]:
    """Closed-loop points for two server settings at each concurrency, every round.

    `modes` is [(name, Server keyword arguments)] x 2. At each concurrency of each round the two
    run back to back (the first one first in odd rounds, the other in even ones, so order
    effects cancel), so each pair compared was measured within a minute of itself (the
    machine's other load drifts). Returns the raw points and, per concurrency, one
    {mode: point} per round."""
    raw: list[dict] = []
    pairs: dict[int, list[dict]] = {c: [] for c in conc}
    for rnd in range(rounds):
        for c in conc:
            pair = {}
            order = list(modes)
            if rnd % 2:
                order.reverse()
            for mode, kw in order:
                state = machine_state()
                log(f"round {rnd + 1}/{rounds}: {log_name} {mode}, concurrency {c}")
                with make_server(log_name, mode, c, kw) as srv:
                    limits = srv.model().get("limits", {})
                    p = closed_loop(srv, body, c, args.warmup, args.duration, args.timeout)
                workers = limits.get("engine_workers") or 1  # absent before --workers existed
                p.update(mode=mode, round=rnd + 1, state=state, queue_capacity=limits.get("queue_capacity"),
                         workers=workers, intra_op_threads=limits.get("intra_op_threads"),
                         ort_busy_per_worker=p["ort_busy_fraction"] / workers)
                raw.append(p)
                pair[mode] = p
                la = p["latency_ms"]
                log(f"  {p['requests_per_s']:.2f} req/s, p50 {fmt(la['p50'])} ms, p99 {fmt(la['p99'])} ms, "
                    f"mean batch {fmt(p['mean_batch'], 2)}, workers {workers}, statuses {p['statuses']}")
            pairs[c].append(pair)
    return raw, pairs


def paired_ratios(pairs: dict[int, list[dict]], a: str, b: str) -> list[dict]:
    """Per concurrency: a over b for throughput and latency, within each round; medians."""
    rows = []
    for c, rounds in pairs.items():
        r = {"concurrency": c}
        tp = [ratio(x[a]["requests_per_s"], x[b]["requests_per_s"]) for x in rounds]
        r["throughput"], r["throughput_rounds"] = median(tp), tp
        for q in ("p50", "p95", "p99"):
            v = [ratio(x[a]["latency_ms"][q], x[b]["latency_ms"][q]) for x in rounds]
            r[q], r[q + "_rounds"] = median(v), v
        rows.append(r)
    return rows


def scaling(pairs: dict[int, list[dict]], mode: str) -> dict[int, dict]:
    """Per concurrency: `mode`'s throughput over its own at C = 1, within each round; medians."""
    if 1 not in pairs:
        return {}
    out = {}
    for c, rounds in pairs.items():
        v = [ratio(x[mode]["requests_per_s"], one[mode]["requests_per_s"]) for x, one in zip(rounds, pairs[1])]
        out[c] = {"over_c1": median(v), "rounds": v}
    return out


def markdown(res: dict) -> str:
    cfg = res["config"]
    st = res["state_start"]
    lines = [
        f"# pmg bench, {res['started']}",
        "",
        f"Bundle `{cfg['bundle']}` (`{res['model_id']}`), request: {cfg['frames']} frames, "
        f"{cfg['keyframes']} keyframes, stages {cfg['stages']}, steps {cfg['steps']}, guidance {cfg['guidance']}, "
        f"samples 1; ORT intra-op threads {cfg['threads']} (service and Python); "
        f"{cfg['rounds']} round(s); {cfg['duration_s']} s per load point after >= {cfg['warmup_s']} s warm-up.",
        f"Machine: {res['machine'].get('Model name', '?')}, {res['machine']['nproc']} CPUs; "
        f"load average at start {', '.join(f'{x:.2f}' for x in st['loadavg'])}; "
        f"training running: {st['training_running']}; a Rust build running: {st.get('rust_build_running')} "
        f"(per point: in the JSON). Run took {res.get('wall_s')} s.",
        "",
    ]
    if res.get("points"):
        lines += ["## Load (closed loop, one keep-alive connection per client)", "",
                  "Medians over the rounds; req/s range over the rounds in brackets. Engine workers: the "
                  "server's default. ORT busy: the workers' time inside ONNX Runtime calls over the window, "
                  "per worker.", "",
                  "| batching | workers | C | req/s | frames/s | p50 ms | p95 ms | p99 ms | mean batch | ORT busy | non-200 |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for p in res["points"]:
            la = p["latency_ms"]
            bad = sum(v for k, v in p["statuses"].items() if k != "200")
            lines.append(f"| {p['mode']} (max-batch {p['max_batch']}) | {fmt(p.get('workers'))} | {p['concurrency']} | "
                         f"{fmt(p['requests_per_s'], 1)}{spread(p['requests_per_s_rounds'], 1)} | "
                         f"{fmt(p['frames_per_s'], 0)} | {fmt(la['p50'])} | {fmt(la['p95'])} | {fmt(la['p99'])} | "
                         f"{fmt(p['mean_batch'], 2)} | {pct_str(p.get('ort_busy_per_worker'))} | {bad} |")
        lines += ["", "Batching on / off at the same concurrency, paired within each round (the two points of a "
                      "pair run back to back, in alternating order), median over the rounds (range in brackets). Throughput: > 1 is "
                      "better; latency: < 1 is better. At C = 1 both settings do the same work, so that row shows "
                      "the run's noise.", "",
                  "| C | req/s on/off | p50 on/off | p95 on/off | p99 on/off |", "|---|---|---|---|---|"]
        for r in res["ratios"]["batching_on_over_off"]:
            lines.append(f"| {r['concurrency']} | {fmt(r['throughput'], 2)}{spread(r['throughput_rounds'])} | "
                         f"{fmt(r['p50'], 2)}{spread(r['p50_rounds'])} | {fmt(r['p95'], 2)} | {fmt(r['p99'], 2)} |")
        lines.append("")
    if res.get("workers_points"):
        w = res["workers"]
        new_workers = next((p["workers"] for p in res["workers_points"] if p["mode"] == "new"), None)
        lines += ["## Engine workers: the old default against the new one (closed loop)", "",
                  f"Request: text only, {w['frames']} frames, stages {cfg['stages']}, steps {cfg['steps']}, "
                  f"guidance {cfg['guidance']}, seed 7, samples 1. *old*: `pmg serve --workers 1 --threads 1` "
                  f"(one engine thread, the default before `--workers`); *new*: no flags (the defaults: "
                  f"{fmt(new_workers)} workers, one per core available, 1 intra-op thread each). Both "
                  "max-batch 8, every other flag default. Medians over the rounds (req/s range in brackets); "
                  "x C=1: throughput over the same setting's at C = 1, paired within each round.", "",
                  "| default | workers | C | req/s | x C=1 | frames/s | p50 ms | p95 ms | p99 ms | mean batch | "
                  "ORT busy | non-200 |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for p in res["workers_points"]:
            la = p["latency_ms"]
            bad = sum(v for k, v in p["statuses"].items() if k != "200")
            sc = w["scaling"].get(p["mode"], {}).get(str(p["concurrency"]), {})
            lines.append(f"| {p['mode']} | {fmt(p['workers'])} | {p['concurrency']} | "
                         f"{fmt(p['requests_per_s'], 1)}{spread(p['requests_per_s_rounds'], 1)} | "
                         f"{fmt(sc.get('over_c1'), 2)} | {fmt(p['frames_per_s'], 0)} | {fmt(la['p50'])} | "
                         f"{fmt(la['p95'])} | {fmt(la['p99'])} | {fmt(p['mean_batch'], 2)} | "
                         f"{pct_str(p.get('ort_busy_per_worker'))} | {bad} |")
        lines += ["", "New default / old, paired within each round, median over the rounds (range in brackets). "
                      "Throughput: > 1 is better; latency: < 1 is better.", "",
                  "| C | req/s new/old | p50 new/old | p95 new/old | p99 new/old |", "|---|---|---|---|---|"]
        for r in res["ratios"]["workers_new_over_old"]:
            lines.append(f"| {r['concurrency']} | {fmt(r['throughput'], 2)}{spread(r['throughput_rounds'])} | "
                         f"{fmt(r['p50'], 2)}{spread(r['p50_rounds'])} | {fmt(r['p95'], 2)} | {fmt(r['p99'], 2)} |")
        target = w.get("target")
        if target:
            lines += ["", f"Issue 11's target: with the default flags, 16 clients get >= 1.5x the throughput of "
                          f"1 client (same run), with no non-200 answer. Measured: "
                          f"{fmt(target['over_c1'], 2)}x{spread(target['rounds'])}, {target['non_200']} non-200: "
                          f"**{'met' if target['met'] else 'not met'}**."]
        lines.append("")
    s = res.get("single")
    if s:
        rust, py = s["rust"], s.get("python")
        lines += ["## One request at a time: service vs Python reference", "",
                  f"{rust['reps']} measured requests each (pooled over the rounds), after warm-up ones.", "",
                  "| | p50 ms | mean ms | ORT ms / request | ORT share |", "|---|---|---|---|---|",
                  f"| Rust service, client-side (HTTP + JSON) | {fmt(rust['latency_ms']['p50'])} | "
                  f"{fmt(rust['latency_ms']['mean'])} | {fmt(rust['ort_ms_per_request'])} | "
                  f"{fmt((rust['ort_share'] or 0) * 100, 0)}-{fmt((rust['ort_share_upper'] or 0) * 100, 0)}% |",
                  f"| Rust service, server `timings.total_ms` | {fmt(rust['server_total_ms']['p50'])} | "
                  f"{fmt(rust['server_total_ms']['mean'])} | | |"]
        if py:
            lines.append(f"| Python `generate_bundle` (ORT + diffusers UniPC) | {fmt(py['latency_ms']['p50'])} | "
                         f"{fmt(py['latency_ms']['mean'])} | {fmt(py['ort_ms_per_request'])} | "
                         f"{fmt(py['ort_share'] * 100, 0)}% |")
            r = res["ratios"]["python_over_rust"]
            lines += ["", f"Python / Rust, paired within each round, median over the rounds: p50 latency "
                          f"{fmt(r['p50_client'], 2)}x{spread(r['p50_client_rounds'])} (against the service's "
                          f"server-side time: {fmt(r['p50_server'], 2)}x); time outside ONNX Runtime per request "
                          f"{fmt(r['non_ort_ms'], 2)}x; ORT time per request {fmt(r['ort_ms'], 2)}x."]
        lines += ["", "ORT share, service: from the sums of the three graphs' call histograms "
                      "(pmg_text_encode_duration_seconds + pmg_fsd_duration_seconds + pmg_step_duration_seconds) "
                      "over the pmg_request_duration_seconds sum, to text + all stages from the responses' "
                        "`timings` (also the UniPC arithmetic and slot packing: an upper bound) "
                        f"over the same ({fmt(rust['engine_ms_per_request'])} of "
                        f"{fmt(rust['request_ms_per_request'])} ms). Python: time inside InferenceSession.run "
                        "(all three graphs) over the generate_bundle call."]
        if py:
            per = ", ".join(f"{g} {fmt(v)} ms ({fmt(py['ort_calls_per_request'][g], 0)} calls)"
                            for g, v in py["ort_ms_per_graph"].items())
            lines.append(f"Python ORT time per request by graph: {per}.")
        lines.append("")
        i8 = s.get("int8")
        if i8:
            r = res["ratios"]["fp32_over_int8"]
            d = res["int8_motion_difference_m"]
            lines += ["## One request at a time: the service's int8 graphs vs fp32", "",
                      f"`pmg serve --int8` runs the int8 variants of {', '.join(res['config']['int8_graphs'])}"
                      + ("" if len(res["config"]["int8_graphs"]) == 3 else " (the other graphs stay fp32)")
                      + f"; each round measures fp32 and then int8, {i8['reps']} requests each in all.", "",
                      "| | p50 ms | mean ms | ORT ms / request |", "|---|---|---|---|",
                      f"| fp32 | {fmt(rust['latency_ms']['p50'])} | {fmt(rust['latency_ms']['mean'])} | "
                      f"{fmt(rust['ort_ms_per_request'])} |",
                      f"| int8 | {fmt(i8['latency_ms']['p50'])} | {fmt(i8['latency_ms']['mean'])} | "
                      f"{fmt(i8['ort_ms_per_request'])} |", "",
                      f"fp32 / int8, paired within each round, median over the rounds: p50 latency "
                      f"{fmt(r['p50_client'], 2)}x{spread(r['p50_client_rounds'])}; ORT time per request "
                      f"{fmt(r['ort_ms'], 2)}x{spread(r['ort_ms_rounds'])}. The same request and seed give joints "
                      f"that differ by max {d['max'] * 100:.2f} cm, mean {d['mean'] * 100:.2f} cm (int8 against "
                      "fp32, over all frames and joints).", ""]
    return "\n".join(lines)


def pct_str(v) -> str:
    return "-" if v is None else f"{v * 100:.0f}%"


def pool_single(rounds: list[dict]) -> dict:
    """Single-request results of several rounds -> one (latencies pooled, per-request means)."""
    if len(rounds) == 1:
        return {k: v for k, v in rounds[0].items() if k != "joints"}
    lat = [x for r in rounds for x in r["latencies_ms"]]
    n = len(lat)
    out = {"reps": n, "latencies_ms": lat,
           "latency_ms": {"p50": pct(lat, 50), "mean": float(np.mean(lat)), "min": float(np.min(lat)),
                          "p95": pct(lat, 95)}}
    if "server_total_ms" in rounds[0]:  # the service
        out["server_total_ms"] = {"p50": median(r["server_total_ms"]["p50"] for r in rounds),
                                  "mean": float(np.mean([r["server_total_ms"]["mean"] for r in rounds]))}
        for k in ("ort_ms_per_request", "engine_ms_per_request", "request_ms_per_request"):
            out[k] = float(np.mean([r[k] for r in rounds]))
        req = sum(r["metrics_delta"]["request_seconds"] for r in rounds)
        ortsum = sum(r["metrics_delta"]["ort_seconds"] for r in rounds)
        out["ort_share"] = ortsum / req if req else None
        out["ort_share_upper"] = out["engine_ms_per_request"] / out["request_ms_per_request"]
        out["metrics_delta"] = {"request_seconds": req, "ort_seconds": ortsum}
    else:  # Python
        out["ort_ms_per_request"] = float(np.mean([r["ort_ms_per_request"] for r in rounds]))
        out["ort_share"] = out["ort_ms_per_request"] / out["latency_ms"]["mean"]
        graphs = rounds[0]["ort_ms_per_graph"]
        out["ort_ms_per_graph"] = {g: float(np.mean([r["ort_ms_per_graph"][g] for r in rounds])) for g in graphs}
        out["ort_calls_per_request"] = rounds[0]["ort_calls_per_request"]
        out["onnxruntime"] = rounds[0].get("onnxruntime")
    out["rounds"] = rounds
    return out


def point_problems(point: dict, name: str) -> list[str]:
    """What is wrong with one load point (no successful answer in its window, or any
    answer that is not a 200), each message starting with ``name``."""
    out = []
    if point["ok"] == 0:
        out.append(f"{name}: no successful request in the window")
    bad = {k: v for k, v in point["statuses"].items() if k != "200"}
    if bad:
        out.append(f"{name}: non-200 answers {bad}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=os.environ.get("PMG_BIN", str(ROOT / "target" / "release" / "pmg")))
    ap.add_argument("--bundle", default=os.environ.get("PMG_BUNDLE", "models/bundles/tiny"))
    ap.add_argument("--ort-dylib", default=None, help="libonnxruntime.so (default: ORT_DYLIB_PATH, else models/.venv's)")
    ap.add_argument("--threads", type=int, default=1,
                    help="ORT intra-op threads per session, service and Python alike (default 1; see "
                         "docs/performance.md on why not nproc here); not the engine-workers comparison, "
                         "whose two settings are fixed")
    ap.add_argument("--concurrency", default="1,4,16,32", help="comma-separated client counts")
    ap.add_argument("--max-batch", type=int, default=None,
                    help="--max-batch for 'batching on' (default: the server's own default)")
    ap.add_argument("--queue-capacity", type=int, default=None,
                    help="--queue-capacity (default: the server's; must exceed the largest concurrency)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="repeat every measurement this many times, interleaved; report medians (default 3)")
    ap.add_argument("--duration", type=float, default=8.0, help="measured seconds per load point and round")
    ap.add_argument("--warmup", type=float, default=2.0, help="unmeasured seconds at the start of each point")
    ap.add_argument("--reps", type=int, default=10, help="measured single requests per round, service and Python each")
    ap.add_argument("--single-warmup", type=int, default=3)
    ap.add_argument("--frames", type=int, default=None, help="override loadtest/request.json's frames")
    ap.add_argument("--stages", type=int, default=None, help="default: the bundle's")
    ap.add_argument("--steps", type=int, default=None, help="default: the bundle's")
    ap.add_argument("--guidance", type=float, default=None, help="default: the bundle's")
    ap.add_argument("--workers-frames", type=int, default=120,
                    help="frames of the engine-workers comparison's text-only request (default 120)")
    ap.add_argument("--skip-load", action="store_true", help="skip both load comparisons")
    ap.add_argument("--skip-batching", action="store_true", help="skip the batching on/off load points")
    ap.add_argument("--skip-workers", action="store_true",
                    help="skip the engine-workers load points (old default against new)")
    ap.add_argument("--skip-python", action="store_true")
    ap.add_argument("--skip-int8", action="store_true",
                    help="skip the service's int8-vs-fp32 single-request comparison (run when the bundle "
                         "has int8 graphs)")
    ap.add_argument("--smoke", action="store_true",
                    help="CI: 1 round, concurrency 1,4, 2 s points, 3 reps; fails on any non-200")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"), help="directory for <date>.json and .md")
    ap.add_argument("--timeout", type=float, default=300.0, help="client timeout per request, s")
    args = ap.parse_args(argv)

    if args.smoke:
        args.concurrency, args.duration, args.warmup, args.rounds = "1,4", 2.0, 0.5, 1
        args.reps, args.single_warmup = 3, 1
    bin_path = str(Path(args.bin).resolve()) if Path(args.bin).exists() else args.bin
    if not Path(bin_path).is_file():
        sys.exit(f"bench: no pmg binary at {bin_path}: build it with `cargo build --release -p pmg-server` "
                 "or pass --bin / PMG_BIN")
    bundle = Path(args.bundle)
    if not bundle.is_absolute():
        bundle = (ROOT / bundle) if (ROOT / bundle).exists() else bundle.resolve()
    if not (bundle / "manifest.json").is_file():
        sys.exit(f"bench: no bundle at {bundle} (manifest.json missing)")
    manifest = json.loads((bundle / "manifest.json").read_text())
    defaults = manifest["defaults"]
    ort = args.ort_dylib or default_ort()
    # Graphs with an int8 variant: `pmg serve --int8` runs these (the others stay fp32).
    int8_graphs = [g for g, spec in manifest["graphs"].items() if spec.get("int8")]
    conc = [int(c) for c in args.concurrency.split(",") if c.strip()]
    rounds = max(1, args.rounds)

    req = json.loads(REQUEST.read_text())
    if args.frames is not None:
        req["frames"] = args.frames
    req["stages"] = args.stages if args.stages is not None else defaults["stages"]
    req["steps"] = args.steps if args.steps is not None else defaults["steps"]
    req["guidance"] = args.guidance if args.guidance is not None else defaults["guidance"]
    req["samples"] = 1
    body = json.dumps(req).encode()
    # The engine-workers comparison's request: issue 11's, text only, 120 frames.
    motion = manifest.get("motion", {})
    workers_frames = max(motion.get("min_frames", 1), min(args.workers_frames, motion.get("max_frames", 10**6)))
    workers_req = {"text": req["text"], "frames": workers_frames, "stages": req["stages"], "steps": req["steps"],
                   "guidance": req["guidance"], "seed": 7, "samples": 1}
    workers_body = json.dumps(workers_req).encode()

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H%MZ")
    res: dict = {
        "started": stamp,
        "command": " ".join(sys.argv),
        "model_id": manifest.get("model_id"),
        "config": {"bundle": os.path.relpath(bundle, ROOT) if str(bundle).startswith(str(ROOT)) else str(bundle),
                   "bin": os.path.relpath(bin_path, ROOT) if bin_path.startswith(str(ROOT)) else bin_path,
                   "ort_dylib": ort, "threads": args.threads, "rounds": rounds,
                   "frames": req["frames"], "keyframes": len(req.get("keyframes") or []), "stages": req["stages"],
                   "steps": req["steps"], "guidance": req["guidance"], "concurrency": conc,
                   "duration_s": args.duration, "warmup_s": args.warmup, "reps_per_round": args.reps,
                   "smoke": args.smoke, "int8_graphs": int8_graphs, "workers_frames": workers_frames,
                   "server_defaults": {
                       f: server_default(bin_path, f) for f in ("max-batch", "queue-capacity", "max-queue-delay-ms",
                                                                "max-batch-frames", "threads", "workers")}},
        "bin_sha256": sha256(bin_path),
        "machine": machine_info(),
        "git": git_state(),
        "state_start": machine_state(),
        "points": [],
        "points_raw": [],
        "ratios": {},
    }
    t_run = time.time()

    # 1. load points: batching on and off ---------------------------------------------------
    def batching_server(name, mode, c, kw):
        return Server(bin_path, str(bundle), ort, args.threads, kw["max_batch"], args.queue_capacity,
                      logs / f"server-{mode}-c{c}.log")

    if not args.skip_load and not args.skip_batching:
        raw, pairs = load_points([("on", {"max_batch": args.max_batch}), ("off", {"max_batch": 1})], conc, rounds,
                                 body, args, "batching", batching_server)
        default_mb = res["config"]["server_defaults"]["max-batch"]
        for p in raw:
            p["max_batch"] = 1 if p["mode"] == "off" else (args.max_batch or default_mb)
        res["points_raw"] = raw
        res["points"] = aggregate_points(raw, ["on", "off"])
        res["ratios"]["batching_on_over_off"] = paired_ratios(pairs, "on", "off")

    # 2. load points: engine workers, the old default against the new --------------------
    def workers_server(name, mode, c, kw):
        return Server(bin_path, str(bundle), ort, kw.get("threads"), None, args.queue_capacity,
                      logs / f"server-workers-{mode}-c{c}.log", workers=kw.get("workers"))

    if not args.skip_load and not args.skip_workers:
        raw, pairs = load_points([("new", {}), ("old", {"workers": 1, "threads": 1})], conc, rounds,
                                 workers_body, args, "workers", workers_server)
        default_mb = res["config"]["server_defaults"]["max-batch"]
        for p in raw:
            p["max_batch"] = default_mb
        res["workers_points_raw"] = raw
        res["workers_points"] = aggregate_points(raw, ["new", "old"])
        res["ratios"]["workers_new_over_old"] = paired_ratios(pairs, "new", "old")
        sc = {m: {str(c): v for c, v in scaling(pairs, m).items()} for m in ("new", "old")}
        res["workers"] = {"frames": workers_frames, "request": workers_req, "scaling": sc}
        if 1 in pairs and 16 in pairs:
            t = sc["new"]["16"]
            bad = sum(v for p in raw if p["mode"] == "new" and p["concurrency"] in (1, 16)
                      for k, v in p["statuses"].items() if k != "200")
            res["workers"]["target"] = {**t, "non_200": bad,
                                        "met": bool(t["over_c1"] is not None and t["over_c1"] >= 1.5 and bad == 0)}
        log("workers: new/old throughput " + ", ".join(
            f"C={r['concurrency']} {fmt(r['throughput'], 2)}x" for r in res["ratios"]["workers_new_over_old"]))

    # 2. single request: service, its int8 variant, then Python (never two at once) --------
    py_exe = os.environ.get("PMG_PYTHON", str(ROOT / "models" / ".venv" / "bin" / "python"))
    rust_rounds, int8_rounds, py_rounds = [], [], []
    for rnd in range(rounds):
        log(f"round {rnd + 1}/{rounds}: single requests, the service")
        with Server(bin_path, str(bundle), ort, args.threads, args.max_batch, args.queue_capacity,
                    logs / "server-single.log") as srv:
            rust_rounds.append(single_requests(srv, body, args.single_warmup, args.reps, args.timeout))
        log(f"  p50 {rust_rounds[-1]['latency_ms']['p50']:.1f} ms")
        if int8_graphs and not args.skip_int8:
            log(f"round {rnd + 1}/{rounds}: single requests, the service with --int8 ({', '.join(int8_graphs)})")
            with Server(bin_path, str(bundle), ort, args.threads, args.max_batch, args.queue_capacity,
                        logs / "server-single-int8.log", int8=True) as srv:
                int8_rounds.append(single_requests(srv, body, args.single_warmup, args.reps, args.timeout))
            log(f"  p50 {int8_rounds[-1]['latency_ms']['p50']:.1f} ms")
        if args.skip_python:
            continue
        log(f"round {rnd + 1}/{rounds}: single requests, Python reference (pmg.sampler.generate_bundle)")
        cmd = [py_exe, str(ROOT / "bench" / "reference.py"), "--bundle", str(bundle), "--request", "-",
               "--threads", str(args.threads), "--reps", str(args.reps), "--warmup", str(args.single_warmup)]
        proc = subprocess.run(cmd, input=body, capture_output=True, timeout=3600)
        if proc.returncode != 0:
            sys.exit(f"bench: the Python reference failed ({proc.returncode}):\n{proc.stderr.decode()[-3000:]}")
        py_rounds.append(json.loads(proc.stdout))
        log(f"  p50 {py_rounds[-1]['latency_ms']['p50']:.1f} ms")
    rust = pool_single(rust_rounds)
    res["single"] = {"rust": rust, "state": machine_state()}
    if int8_rounds:
        i8 = pool_single(int8_rounds)
        res["single"]["int8"] = i8
        fp = np.asarray(rust_rounds[0]["joints"], dtype=np.float64)
        q = np.asarray(int8_rounds[0]["joints"], dtype=np.float64)
        dist = np.linalg.norm(fp - q, axis=-1)  # per frame and joint, metres
        p50 = [ratio(r["latency_ms"]["p50"], i["latency_ms"]["p50"]) for r, i in zip(rust_rounds, int8_rounds)]
        ort_r = [ratio(r["ort_ms_per_request"], i["ort_ms_per_request"]) for r, i in zip(rust_rounds, int8_rounds)]
        res["ratios"]["fp32_over_int8"] = {"p50_client": median(p50), "p50_client_rounds": p50,
                                           "ort_ms": median(ort_r), "ort_ms_rounds": ort_r}
        res["int8_motion_difference_m"] = {"max": float(dist.max()), "mean": float(dist.mean())}
        log(f"int8: p50 {i8['latency_ms']['p50']:.1f} ms, fp32 / int8 {fmt(median(p50), 2)}x; joints differ by "
            f"max {dist.max():.4f} m, mean {dist.mean():.4f} m")
    log(f"service: p50 {rust['latency_ms']['p50']:.1f} ms (server {rust['server_total_ms']['p50']:.1f} ms), "
        f"ORT share {fmt((rust['ort_share'] or 0) * 100, 0)}-{fmt((rust['ort_share_upper'] or 0) * 100, 0)}%")
    if py_rounds:
        py = pool_single(py_rounds)
        res["single"]["python"] = py

        def non_ort(r):  # means on both sides: the ORT time per request is a mean too
            return r["latency_ms"]["mean"] - r["ort_ms_per_request"]

        p50c = [ratio(p["latency_ms"]["p50"], r["latency_ms"]["p50"]) for p, r in zip(py_rounds, rust_rounds)]
        p50s = [ratio(p["latency_ms"]["p50"], r["server_total_ms"]["p50"]) for p, r in zip(py_rounds, rust_rounds)]
        res["ratios"]["python_over_rust"] = {
            "p50_client": median(p50c), "p50_client_rounds": p50c,
            "p50_server": median(p50s), "p50_server_rounds": p50s,
            "mean_client": median(ratio(p["latency_ms"]["mean"], r["latency_ms"]["mean"])
                                  for p, r in zip(py_rounds, rust_rounds)),
            "ort_ms": median(ratio(p["ort_ms_per_request"], r["ort_ms_per_request"])
                             for p, r in zip(py_rounds, rust_rounds)),
            "non_ort_ms": median(ratio(non_ort(p), non_ort(r)) for p, r in zip(py_rounds, rust_rounds)),
        }
        log(f"Python: p50 {py['latency_ms']['p50']:.1f} ms: "
            f"{res['ratios']['python_over_rust']['p50_client']:.2f}x the service")

    res["state_end"] = machine_state()
    res["wall_s"] = round(time.time() - t_run, 1)

    # checks (the smoke run's point) -------------------------------------------------------
    problems = []
    for part, points in (("batching", res["points_raw"]), ("workers", res.get("workers_points_raw", []))):
        for p in points:
            problems += point_problems(p, f"{part} {p['mode']} c={p['concurrency']}")
    res["problems"] = problems

    path = out / f"{stamp}.json"
    path.write_text(json.dumps(res, indent=1) + "\n")
    md = markdown(res)
    (out / f"{stamp}.md").write_text(md + "\n")
    print(md)
    log(f"wrote {path} and {path.with_suffix('.md')} in {res['wall_s']} s")
    if problems:
        for pr in problems:
            log("PROBLEM: " + pr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
