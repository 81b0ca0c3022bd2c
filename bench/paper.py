#!/usr/bin/env python3
"""The paper-size model, timed (issue 11): per-motion latency of the service on a bundle of
the paper's generator sizes (bench/paper_bundle.py: d 512, 4 FSD + 4 TGB layers, 8 heads,
FFN 2048, random weights, tiny text encoder), for several server settings in one run, at one
client and under load. docs/performance.md, "The paper-size model", explains the method.

    bench/run.sh --paper                                   # the full run, ~17 min on 2 cores
                                                           # (+ ~3 min the first time: the bundle)
    bench/run.sh --paper --d-model 64 --layers 1 --smoke --out target/bench-paper-smoke
                                                           # smoke test of the script, ~2 min

The request: 196 frames, K = 3 stages, 10 steps, classifier-free guidance at the bundle's
default (3.0), one keyframe (a pose of server/web/poses.json, "walk, left foot forward" at
frame 98 by default), text "a person walks forward and then stands still", seed 7, one sample.

The settings (--settings): *old* `--workers 1 --threads 1` (the default before --workers),
*new* no flags (one worker per core, one intra-op thread each), *w1t2* `--workers 1 --threads
2` (one request on both cores), *int8* `--int8` (the new default on the int8 graphs); also
available: *int8-w1t2* `--int8 --workers 1 --threads 2`, and *old-unsplit* / *new-unsplit*, old
and new with `--no-stage-cache` (the unsplit denoiser: what the stage graphs save).

Per round (--rounds, 2) and setting (the order reversed in every other round): a fresh `pmg
serve`, --single-warmup unmeasured requests and --reps measured ones from one client, one
after another (bench.py's single_requests); then for each --concurrency (4, 16) a fresh `pmg
serve` and bench.py's closed loop (C clients, each sending its next request when its last one
came back; the window opens after --warmup s and once every client has had an answer, and
lasts --duration s). Reported: at one client p50 / p90 / mean over all rounds' requests; under
load throughput (motions/s: answers in the window over its length, and C / mean latency, which
bursts of completions do not quantize), seconds per motion (1 / the latter) and p50 / p90
latency, each the median over the rounds; and each time figure over the paper's 0.54 s per
motion (RTX 3090, Table V) and over the 0.25 s goal (< 1: faster). Writes <out>/<date>-paper.json
and .md; the servers' logs go to <out>/logs/.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench as B  # noqa: E402  (bench/bench.py: the server starter and the clients)

ROOT = B.ROOT
PAPER_S = 0.54  # s per motion, the paper's Table V (RTX 3090)
GOAL_S = 0.25  # s per motion, issue 11's goal on these 2 cores
POSES = ROOT / "server" / "web" / "poses.json"
TEXT = "a person walks forward and then stands still"

# name -> (flags as a user types them, Server keyword arguments)
SETTINGS = {
    "old": ("--workers 1 --threads 1", {"workers": 1, "threads": 1}),
    "new": ("", {}),
    "w1t2": ("--workers 1 --threads 2", {"workers": 1, "threads": 2}),
    "int8": ("--int8", {"int8": True}),
    "int8-w1t2": ("--int8 --workers 1 --threads 2", {"workers": 1, "threads": 2, "int8": True}),
    # the stage graphs' saving (prepare once per stage, then step) against the unsplit denoiser
    "old-unsplit": ("--workers 1 --threads 1 --no-stage-cache", {"workers": 1, "threads": 1, "no_stage_cache": True}),
    "new-unsplit": ("--no-stage-cache", {"no_stage_cache": True}),
}
DEFAULT_SETTINGS = "old,new,w1t2,int8"
SIZE_FLAGS = ("d_model", "layers", "fsd_layers", "tgb_layers", "heads", "ffn")


def ort_version(lib: str) -> str | None:
    m = re.search(r"libonnxruntime\.so\.(\d+\.\d+\.\d+)", os.path.basename(os.path.realpath(lib)))
    if m:
        return m.group(1)
    try:
        from importlib.metadata import version

        return version("onnxruntime") + " (the Python package; the library's name has no version)"
    except Exception:  # noqa: BLE001
        return None


def get_bundle(args) -> dict:
    """The bundle to time: --bundle as it is, else bench/paper_bundle.py's (built when absent)."""
    if args.bundle:
        d = Path(args.bundle).resolve()
        man = json.loads((d / "manifest.json").read_text())
        return {"bundle": str(d), "model_id": man["model_id"], "model": man["model"],
                "text_encoder": man["text_encoder"]["kind"], "parameters": man["model"]["parameters"],
                "int8_graphs": [g for g, s in man["graphs"].items() if s.get("int8")], "built": False}
    cmd = [sys.executable, str(ROOT / "bench" / "paper_bundle.py"), "--if-current"]
    for k in SIZE_FLAGS:
        v = getattr(args, k)
        if v is not None:
            cmd += ["--" + k.replace("_", "-"), str(v)]
    if args.bundle_out:
        cmd += ["--out", args.bundle_out]
    if args.no_golden:
        cmd.append("--no-golden")
    if args.rebuild:
        cmd.remove("--if-current")
    B.log("bundle: " + " ".join(cmd[1:]))
    t0 = time.time()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    if proc.returncode != 0:
        sys.exit(f"bench: bench/paper_bundle.py failed ({proc.returncode})")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["wall_s"] = round(time.time() - t0, 1)
    return res


def request_body(args, defaults: dict) -> tuple[dict, bytes]:
    poses = {p["name"]: p for p in json.loads(POSES.read_text())}
    if args.keyframe_pose not in poses:
        sys.exit(f"bench: no pose {args.keyframe_pose!r} in {POSES.relative_to(ROOT)}; there are: {', '.join(poses)}")
    if not 0 <= args.keyframe_frame < args.frames:
        sys.exit(f"bench: --keyframe-frame {args.keyframe_frame} outside 0..{args.frames - 1}")
    req = {"text": args.text, "frames": args.frames,
           "keyframes": [{"frame": args.keyframe_frame, "joints": poses[args.keyframe_pose]["joints"]}],
           "stages": args.stages if args.stages is not None else defaults["stages"],
           "steps": args.steps if args.steps is not None else defaults["steps"],
           "guidance": args.guidance if args.guidance is not None else defaults["guidance"],
           "seed": 7, "samples": 1}
    return req, json.dumps(req).encode()


def rel(p: str) -> str:
    return os.path.relpath(p, ROOT) if str(p).startswith(str(ROOT)) else str(p)


def over(v, ref):
    return (v / ref) if v is not None else None


def fx(v, nd=2) -> str:
    return "-" if v is None else f"{v:.{nd}f}x"


def flags(f: str) -> str:
    return f"`{f}`" if f else "no flags"


def fs(v, nd=3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=os.environ.get("PMG_BIN", str(ROOT / "target" / "release" / "pmg")))
    ap.add_argument("--bundle", help="time this bundle as it is (default: bench/paper_bundle.py's, built when absent)")
    ap.add_argument("--bundle-out", help="where bench/paper_bundle.py builds (default: target/paper-bundle/<sizes>)")
    ap.add_argument("--rebuild", action="store_true", help="rebuild the bundle even when it is there")
    ap.add_argument("--no-golden", action="store_true", help="build the bundle without golden fixtures (faster)")
    ap.add_argument("--d-model", type=int, help="size override for the bundle (paper: 512)")
    ap.add_argument("--layers", type=int, help="FSD and TGB layers (paper: 4 each)")
    ap.add_argument("--fsd-layers", type=int)
    ap.add_argument("--tgb-layers", type=int)
    ap.add_argument("--heads", type=int, help="paper: 8")
    ap.add_argument("--ffn", type=int, help="paper: 2048")
    ap.add_argument("--ort-dylib", default=None, help="libonnxruntime.so (default: ORT_DYLIB_PATH, else models/.venv's)")
    ap.add_argument("--settings", default=DEFAULT_SETTINGS,
                    help=f"comma-separated, of: {', '.join(SETTINGS)} (default {DEFAULT_SETTINGS})")
    ap.add_argument("--concurrency", default="4,16", help="client counts of the load points (default 4,16)")
    ap.add_argument("--rounds", type=int, default=2, help="every measurement this many times, interleaved (2)")
    ap.add_argument("--reps", type=int, default=10, help="measured one-client requests per round and setting (10)")
    ap.add_argument("--single-warmup", type=int, default=2, help="unmeasured one-client requests first (2)")
    ap.add_argument("--duration", type=float, default=30.0,
                    help="measured seconds per load point and round (30: at C = 16 a batch of 8 paper-size motions "
                         "ends at once, every ~13 s on one thread)")
    ap.add_argument("--warmup", type=float, default=3.0, help="unmeasured seconds at the start of a load point (3)")
    ap.add_argument("--frames", type=int, default=196)
    ap.add_argument("--stages", type=int, default=None, help="default: the bundle's (3)")
    ap.add_argument("--steps", type=int, default=None, help="default: the bundle's (10)")
    ap.add_argument("--guidance", type=float, default=None, help="default: the bundle's (3.0)")
    ap.add_argument("--keyframe-pose", default="walk, left foot forward", help="a name in server/web/poses.json")
    ap.add_argument("--keyframe-frame", type=int, default=98)
    ap.add_argument("--text", default=TEXT)
    ap.add_argument("--smoke", action="store_true",
                    help="a quick check of the script: 1 round, 3 reps, 1 warm-up, 3 s load points; fails on any non-200")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results"), help="directory for <date>-paper.json and .md")
    ap.add_argument("--timeout", type=float, default=600.0, help="client timeout per request, s")
    args = ap.parse_args(argv)
    if args.smoke:
        args.rounds, args.reps, args.single_warmup, args.duration, args.warmup = 1, 3, 1, 3.0, 0.5

    names = [s.strip() for s in args.settings.split(",") if s.strip()]
    bad = [s for s in names if s not in SETTINGS]
    if bad or not names:
        sys.exit(f"bench: unknown settings {bad}; known: {', '.join(SETTINGS)}")
    conc = [int(c) for c in args.concurrency.split(",") if c.strip()]
    bin_path = str(Path(args.bin).resolve()) if Path(args.bin).exists() else args.bin
    if not Path(bin_path).is_file():
        sys.exit(f"bench: no pmg binary at {bin_path}: build it with `cargo build --release -p pmg-server` "
                 "or pass --bin / PMG_BIN")
    ort = args.ort_dylib or B.default_ort()

    t_run = time.time()
    bundle = get_bundle(args)
    bdir = bundle["bundle"]
    manifest = json.loads((Path(bdir) / "manifest.json").read_text())
    if any(SETTINGS[s][1].get("int8") for s in names) and not bundle["int8_graphs"]:
        sys.exit(f"bench: {bdir} has no int8 graphs, and the settings include int8")
    req, body = request_body(args, manifest["defaults"])

    out = Path(args.out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H%MZ")
    res: dict = {
        "started": stamp,
        "command": " ".join(sys.argv),
        "bundle": {**bundle, "bundle": rel(bdir)},
        "request": {**req, "keyframes": [{"frame": k["frame"], "pose": args.keyframe_pose} for k in req["keyframes"]]},
        "config": {"bin": rel(bin_path), "ort_dylib": ort, "settings": names, "concurrency": conc,
                   "rounds": args.rounds, "reps_per_round": args.reps, "single_warmup": args.single_warmup,
                   "duration_s": args.duration, "warmup_s": args.warmup, "smoke": args.smoke,
                   "server_defaults": {f: B.server_default(bin_path, f)
                                       for f in ("max-batch", "queue-capacity", "max-batch-frames", "threads",
                                                 "workers")}},
        "references_s": {"paper_rtx3090": PAPER_S, "goal_2_cores": GOAL_S},
        "ort_version": ort_version(ort),
        "bin_sha256": B.sha256(bin_path),
        "machine": B.machine_info(),
        "git": B.git_state(),
        "state_start": B.machine_state(),
        "single_raw": [],
        "load_raw": [],
    }
    B.log(f"bundle {rel(bdir)} ({bundle['model_id']}, {bundle['parameters']:,} parameters); request "
          f"{req['frames']} frames, 1 keyframe, stages {req['stages']}, steps {req['steps']}, guidance {req['guidance']}")

    def server(name: str, what: str, rnd: int):
        kw = SETTINGS[name][1]
        return B.Server(bin_path, bdir, ort, kw.get("threads"), None, None,
                        out / "logs" / f"paper-{name}-{what}-r{rnd}.log", int8=kw.get("int8", False),
                        workers=kw.get("workers"), no_stage_cache=kw.get("no_stage_cache", False))

    for rnd in range(1, args.rounds + 1):
        order = names if rnd % 2 else names[::-1]
        for name in order:
            state = B.machine_state()
            B.log(f"round {rnd}/{args.rounds}: {name} ({SETTINGS[name][0] or 'no flags'}), one client")
            t0 = time.time()
            with server(name, "single", rnd) as srv:
                limits = srv.model().get("limits", {})
                start_s = time.time() - t0
                s = B.single_requests(srv, body, max(1, args.single_warmup), args.reps, args.timeout)
            s.pop("joints", None)
            s.update(setting=name, round=rnd, state=state, start_s=round(start_s, 1),
                     workers=limits.get("engine_workers"), intra_op_threads=limits.get("intra_op_threads"))
            res["single_raw"].append(s)
            B.log(f"  p50 {s['latency_ms']['p50'] / 1e3:.3f} s (server {s['server_total_ms']['p50'] / 1e3:.3f} s), "
                  f"workers {s['workers']}, threads {s['intra_op_threads']}, server start {start_s:.1f} s")
            for c in conc:
                state = B.machine_state()
                B.log(f"round {rnd}/{args.rounds}: {name}, {c} clients")
                with server(name, f"c{c}", rnd) as srv:
                    limits = srv.model().get("limits", {})
                    p = B.closed_loop(srv, body, c, args.warmup, args.duration, args.timeout)
                p.update(setting=name, round=rnd, state=state, workers=limits.get("engine_workers"),
                         intra_op_threads=limits.get("intra_op_threads"))
                res["load_raw"].append(p)
                la = p["latency_ms"]
                B.log(f"  {p['requests_per_s']:.3f} motions/s, p50 {B.fmt(la['p50'])} ms, mean batch "
                      f"{B.fmt(p['mean_batch'], 2)}, statuses {p['statuses']}")

    # aggregate -------------------------------------------------------------------------
    single, load = [], []
    for name in names:
        rs = [r for r in res["single_raw"] if r["setting"] == name]
        lat = np.asarray([x for r in rs for x in r["latencies_ms"]], float) / 1e3
        p50 = float(np.percentile(lat, 50))
        row = {"setting": name, "flags": SETTINGS[name][0], "workers": rs[0]["workers"],
               "intra_op_threads": rs[0]["intra_op_threads"], "requests": int(lat.size),
               "p50_s": p50, "p90_s": float(np.percentile(lat, 90)), "mean_s": float(lat.mean()),
               "min_s": float(lat.min()),
               "server_p50_s": B.median(r["server_total_ms"]["p50"] for r in rs) / 1e3,
               "ort_s_per_request": float(np.mean([r["ort_ms_per_request"] for r in rs])) / 1e3,
               "p50_rounds_s": [r["latency_ms"]["p50"] / 1e3 for r in rs],
               "over_paper": p50 / PAPER_S, "over_goal": p50 / GOAL_S, "goal_met": p50 < GOAL_S}
        if "old" in names and name != "old":  # paired within a round
            old = {r["round"]: r for r in res["single_raw"] if r["setting"] == "old"}
            v = [B.ratio(old[r["round"]]["latency_ms"]["p50"], r["latency_ms"]["p50"]) for r in rs]
            row["speedup_over_old"], row["speedup_over_old_rounds"] = B.median(v), v
        single.append(row)
        for c in conc:
            ps = [p for p in res["load_raw"] if p["setting"] == name and p["concurrency"] == c]
            tp = B.median(p["requests_per_s"] for p in ps)
            # Little's law for a closed loop (every client always has one request out): C / mean
            # latency. Unlike the count in the window, it is not quantized when completions come in
            # bursts (a batch of 8 long requests ends at once, about every 13 s at C = 16 on one thread).
            little = [c / (p["latency_ms"]["mean"] / 1e3) for p in ps if p["latency_ms"]["mean"]]
            tpl = B.median(little)
            statuses: dict[str, int] = {}
            for p in ps:
                for k, v in p["statuses"].items():
                    statuses[k] = statuses.get(k, 0) + v
            spm = (1.0 / tpl) if tpl else None
            lrow = {"setting": name, "flags": SETTINGS[name][0], "concurrency": c, "workers": ps[0]["workers"],
                    "intra_op_threads": ps[0]["intra_op_threads"], "rounds": len(ps),
                    "motions_per_s": tp, "motions_per_s_rounds": [p["requests_per_s"] for p in ps],
                    "motions_per_s_little": tpl, "motions_per_s_little_rounds": little,
                    "s_per_motion": spm, "completed_in_windows": sum(p["ok"] for p in ps),
                    "p50_s": B.median(p["latency_ms"]["p50"] for p in ps if p["latency_ms"]["p50"] is not None),
                    "p90_s": B.median(p["latency_ms"].get("p90") for p in ps),
                    "mean_batch": B.median(p["mean_batch"] for p in ps),
                    "ok": sum(p["ok"] for p in ps), "statuses": statuses,
                    "over_paper": over(spm, PAPER_S), "over_goal": over(spm, GOAL_S),
                    "goal_met": bool(spm is not None and spm < GOAL_S)}
            for q in ("p50_s", "p90_s"):
                lrow[q] = lrow[q] / 1e3 if lrow[q] is not None else None
            load.append(lrow)
    res["single"], res["load"] = single, load
    res["state_end"] = B.machine_state()
    res["wall_s"] = round(time.time() - t_run, 1)

    problems = []
    for p in res["load_raw"]:
        problems += B.point_problems(p, f"{p['setting']} c={p['concurrency']} round {p['round']}")
    res["problems"] = problems

    path = out / f"{stamp}-paper.json"
    path.write_text(json.dumps(res, indent=1) + "\n")
    md = markdown(res)
    path.with_suffix(".md").write_text(md + "\n")
    print(md)
    B.log(f"wrote {path} and {path.with_suffix('.md')} in {res['wall_s']} s")
    for pr in problems:
        B.log("PROBLEM: " + pr)
    return 1 if problems else 0


def markdown(res: dict) -> str:
    b, r, cfg, m = res["bundle"], res["request"], res["config"], res["machine"]
    mo = b["model"]
    st = res["state_start"]
    kf = r["keyframes"][0]
    git = res["git"]
    built = (f"built in this run: checkpoint {b.get('checkpoint_s')} s, export {b.get('export_s')} s"
             + (", with golden fixtures" if b.get("golden") else ", no golden fixtures")) if b.get("built") \
        else "built before this run"
    lines = [
        f"# pmg bench: the paper-size model, {res['started']}",
        "",
        f"`{res['command']}`",
        "",
        f"Bundle `{b['bundle']}` (`{b['model_id']}`): d_model {mo['d_model']}, {mo['fsd_layers']} FSD + "
        f"{mo['tgb_layers']} TGB layers, {mo['heads']} heads, FFN {mo['ffn']}, {b['parameters']:,} generator "
        f"parameters, {'random weights' if b['model_id'] == 'pmg-paper-random' else 'trained weights'}, "
        f"text encoder `{b['text_encoder']}`; int8 graphs: "
        f"{', '.join(b['int8_graphs']) or 'none'}; {built}.",
        f"Request: {r['frames']} frames, 1 keyframe (\"{kf['pose']}\", server/web/poses.json, at frame {kf['frame']}), "
        f"K = {r['stages']} stages, {r['steps']} steps, guidance {r['guidance']} (CFG), \"{r['text']}\", seed "
        f"{r['seed']}, 1 sample.",
        f"Machine: {m.get('Model name', '?')}, {m['nproc']} CPUs ({', '.join(m.get('isa', []))}); load average at "
        f"start {', '.join(f'{x:.2f}' for x in st['loadavg'])}; training running: {st['training_running']}; a Rust "
        f"build running: {st.get('rust_build_running')} (per point: in the JSON).",
        f"Commit `{git['commit'][:12]}`{' (server/ modified)' if git['dirty'] else ''}, binary `{cfg['bin']}` "
        f"(sha256 `{res['bin_sha256'][:12]}...`), ONNX Runtime {res['ort_version']}. {cfg['rounds']} round(s); "
        f"run took {res['wall_s']} s.",
        "",
        "Ratios are the measured time over the reference: the paper's **0.54 s** per motion (RTX 3090, Table V) "
        "and the goal of **0.25 s** per motion on these 2 cores; below 1 is faster.",
        "",
        "## One client (requests one after another)",
        "",
        f"{cfg['reps_per_round']} measured requests per round and setting after {cfg['single_warmup']} warm-up "
        "one(s), pooled over the rounds; client-side latency (HTTP and JSON included).",
        "",
        "| setting | flags | workers x threads | requests | p50 s | p90 s | mean s | server p50 s | x old (speed) | "
        "p50 / 0.54 s | p50 / 0.25 s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in res["single"]:
        lines.append(f"| {s['setting']} | {flags(s['flags'])} | {s['workers']} x {s['intra_op_threads']} | {s['requests']} | "
                     f"{fs(s['p50_s'])} | {fs(s['p90_s'])} | {fs(s['mean_s'])} | {fs(s['server_p50_s'])} | "
                     f"{fx(s.get('speedup_over_old')) if s['setting'] != 'old' else '1'} | "
                     f"{fx(s['over_paper'])} | {fx(s['over_goal'])}{' (met)' if s['goal_met'] else ''} |")
    lines += ["", "x old: the old default's p50 over this setting's, paired within each round, median over the rounds.",
              "", "## Under load (closed loop, one keep-alive connection per client)", "",
              f"Windows of {cfg['duration_s']} s after >= {cfg['warmup_s']} s warm-up and once every client had an "
              "answer; medians over the rounds. Throughput two ways: *window*, the successful answers in the "
              "window over its length; *C / mean*, the clients over the mean latency of those answers (Little's "
              "law for a closed loop), which completions in bursts (a batch of jobs ends at once) do not "
              "quantize. s / motion = 1 / (C / mean): the cost of a motion when the service is kept busy.", "",
              "| setting | flags | C | answers | motions/s (window) | motions/s (C / mean) | s / motion | p50 s | "
              "p90 s | mean batch | non-200 | s / motion / 0.54 s | / 0.25 s |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in res["load"]:
        bad = sum(v for k, v in p["statuses"].items() if k != "200")
        lines.append(f"| {p['setting']} | {flags(p['flags'])} | {p['concurrency']} | {p['completed_in_windows']} | "
                     f"{fs(p['motions_per_s'], 2)} | {fs(p['motions_per_s_little'], 2)} | {fs(p['s_per_motion'])} | {fs(p['p50_s'])} | {fs(p['p90_s'])} | {B.fmt(p['mean_batch'], 2)} | "
                     f"{bad} | {fx(p['over_paper'])} | {fx(p['over_goal'])}{' (met)' if p['goal_met'] else ''} |")
    if res["problems"]:
        lines += ["", "Problems: " + "; ".join(res["problems"])]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
