"""pmg-eval on stored samples: a change to the output stages (pmg.decode, pmg.trust,
pmg.skeleton, pmg.footlock, pmg.floor) measured in seconds on the very samples the
network gave, instead of minutes of sampling with noise that hides a 0.1 cm change.

    python models/scripts/replay_eval.py record SAMPLES.pkl -- PMG-EVAL ARGS
    python models/scripts/replay_eval.py replay SAMPLES.pkl [--variant FILE.py] [-- PMG-EVAL ARGS]
    python models/scripts/replay_eval.py compare --variant FILE.py [--jobs 2] [--json OUT] SAMPLES.pkl...

``record`` runs pmg-eval and stores its arguments and every ``pmg.sampler.sample_with``
result (the normalized features of each generation) in call order. ``replay`` runs
pmg-eval with the same arguments (the recorded ones when none follow ``--``, without
those that write files) and answers each call from the store, so only the output
stages run: the checked-out code, after ``FILE.py`` has run (a variant that patches a
module, for example ``import pmg.trust as T; T.TRUST_NONE = 25.0``). Each call's text,
length, given frames and sampler settings must be the recorded one's (same bundle,
data, seed, clip count and K), else replay stops and says which call differs. The stage
events' decoding, which no figure reads, is skipped on replay.

``compare`` replays every store twice, as checked out and with the variant (each run in
a process of its own, so that a variant's patches end with it), and prints one table:
per data folder, placement, guidance and K values, the stores' mean joint error at each count of given
frames (every K, and lerp) and the root acceleration, all-joint acceleration and
planted-foot slide over all counts, checked-out code -> variant. Both columns are
measured in the same command on the same samples.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import inspect
import json
import pickle
import runpy
import subprocess
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import pmg.sampler as sampler  # noqa: E402
from pmg import evaluate  # noqa: E402
from pmg.motion import NUM_JOINTS  # noqa: E402

_SIGNATURE = inspect.signature(sampler.sample_with)
#: 2: the pmg-eval arguments are stored with the calls; 3: pmg-eval runs the self-check
#: by default (pmg.selfcheck), so a store of format 2 (recorded without it) replays its
#: recorded arguments with --no-self-check.
FORMAT = "replay_eval/3"
_BEFORE_SELF_CHECK = "replay_eval/2"
#: pmg-eval options that write files (with their value, but --write-manifest): a replay
#: of the recorded arguments leaves them out, so that it does not overwrite the record's.
_WRITES = {"--json": 1, "--results": 1, "--figure": 1, "--write-manifest": 0}
#: compare's motion figures: pmg-eval's quality measures over all counts of given frames.
_MOTION = ("root_accel_mps2", "joint_accel_mps2", "slide_speed_mps")


def _key(args: tuple, kwargs: dict) -> tuple:
    """What identifies one sample_with call: text, frames, given frames, K, steps, guidance."""
    a = _SIGNATURE.bind(*args, **kwargs)
    a.apply_defaults()
    a = a.arguments
    return (a["text"], int(a["n_frames"]), tuple(int(f) for f in np.asarray(a["given_frames"]).reshape(-1)),
            int(a["stages"]), int(a["steps"]), float(a["guidance"]))


def _recording(store: list):
    real = sampler.sample_with

    def sample_with(*args, **kwargs):
        res = real(*args, **kwargs)
        store.append((_key(args, kwargs), res))
        return res

    return sample_with


def _replaying(store: list):
    calls = iter(enumerate(store))

    def sample_with(*args, **kwargs):
        key = _key(args, kwargs)
        i, (want, res) = next(calls, (len(store), (None, None)))
        if want != key:
            raise SystemExit(f"replay_eval: call {i} is {key[:3]}..., the record has "
                             f"{'no more calls' if want is None else str(want[:3]) + '...'}: "
                             "replay with the record's pmg-eval arguments")
        return res

    return sample_with, calls


def _final_output_only(real):
    """pmg.sampler.output without the stage events' calls (known= given): no figure reads them."""

    def output(raw, given, transform, *, known=None, **kw):
        if known is not None:
            return SimpleNamespace(joints=np.zeros((len(raw), NUM_JOINTS, 3), np.float32))
        return real(raw, given, transform, **kw)

    return output


def load_store(path) -> tuple[list[str] | None, list]:
    """(the recorded pmg-eval arguments, or None for a store of format 1; the calls)."""
    with open(path, "rb") as f:
        store = pickle.load(f)
    if isinstance(store, list):  # format 1: the calls only
        return None, store
    if store.get("format") == _BEFORE_SELF_CHECK:
        argv = list(store["argv"])
        return (argv if "--no-self-check" in argv else [*argv, "--no-self-check"]), store["calls"]
    if store.get("format") != FORMAT:
        raise SystemExit(f"replay_eval: {path} is a store of format {store.get('format')!r}, not {FORMAT!r}")
    return list(store["argv"]), store["calls"]


def replay_args(argv: list[str]) -> list[str]:
    """Recorded pmg-eval arguments without the options that write files."""
    out, skip = [], 0
    for x in argv:
        if skip:
            skip -= 1
        elif x.split("=", 1)[0] in _WRITES:
            skip = 0 if "=" in x else _WRITES[x.split("=", 1)[0]]
        else:
            out.append(x)
    return out


@contextlib.contextmanager
def replaying(path):
    """Inside, pmg.sampler answers every sample_with call from the store at ``path`` (in
    call order, each checked against the recorded call) and skips the stage events'
    output calls; leaving without an error, every recorded call must have been
    replayed. pmg.sampler is restored on leaving."""
    _, store = load_store(path)
    real_sample, real_output = sampler.sample_with, sampler.output
    sampler.sample_with, calls = _replaying(store)
    sampler.output = _final_output_only(real_output)
    try:
        yield
        left = sum(1 for _ in calls)
        if left:
            raise SystemExit(f"replay_eval: {left} recorded calls were not replayed: "
                             "replay with the record's pmg-eval arguments")
    finally:
        sampler.sample_with, sampler.output = real_sample, real_output


def _replayed(store: str, variant: str | None, argv: list[str]) -> dict:
    """pmg-eval's evaluation dict of one replay, run as a process of its own."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ev.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "replay", store, *(["--variant", variant] if variant else []),
               "--", *argv, "--quiet", "--json", str(out)]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            raise SystemExit(f"replay_eval: the replay of {store}{' with ' + variant if variant else ''} failed:\n"
                             f"{run.stderr.strip()[-2000:]}")
        return json.loads(out.read_text(encoding="utf-8"))


def _k_columns(ev: dict) -> list[str]:
    """The model's columns of an evaluation dict: pmg_k1, pmg_k3, ... (one per K run)."""
    return [c for c in ev["mpjpe_m"]["given_1"] if c.startswith("pmg_k")]


def _group(ev: dict) -> str:
    """A row group of the table: stores of one data folder, placement, guidance and set of
    K values (stores recorded with other ``--stages`` have other columns)."""
    st = ev["settings"]
    ks = ",".join(c[len("pmg_k"):] for c in _k_columns(ev))
    return f"{Path(ev['data']['root']).name} {st['placement']}, guidance {st['guidance']:g}, K {ks}"


def comparison(pairs: list[tuple[dict, dict]]) -> dict:
    """Per group (data folder, placement, guidance and K values): the stores' mean figures, checked-out
    code ("base") and variant, from their (base, variant) evaluation dicts."""
    groups: dict = {}
    for base, var in pairs:
        groups.setdefault(_group(base), []).append((base, var))
    out = {}
    for name, runs in groups.items():
        cols = _k_columns(runs[0][0])
        row = {"stores": len(runs), "error_cm": {}, "all_given": {}}
        for gk in runs[0][0]["mpjpe_m"]:
            row["error_cm"][gk] = {
                **{c: {which: round(100 * float(np.mean([r[i]["mpjpe_m"][gk][c] for r in runs])), 2)
                       for i, which in enumerate(("base", "variant"))} for c in cols},
                "lerp": round(100 * float(np.mean([r[0]["mpjpe_m"][gk]["lerp"] for r in runs])), 2)}
        for k in _MOTION:
            row["all_given"][k] = {c: {which: round(float(np.mean([r[i]["quality"]["all_given"][c][k] for r in runs])), 3)
                                       for i, which in enumerate(("base", "variant"))} for c in cols}
        out[name] = row
    return out


def render_comparison(res: dict, variant: str) -> str:
    counts = list(next(iter(res.values()))["error_cm"])  # given_1, given_2, ...
    lines = [f"checked-out output stages -> {variant}; joint error in cm at non-given frames", "",
             "| data, placement, guidance, K | stores | column | " + " | ".join(
                 g.replace("given_", "") + " given" for g in counts) +
             " | root acc. (m/s^2) | all-joint acc. (m/s^2) | slide (m/s) |",
             "|---|---|---|" + "---|" * (len(counts) + len(_MOTION))]
    for name, row in res.items():
        cols = list(next(iter(row["error_cm"].values())))
        for c in cols:
            cells = [f"{e[c]['base']:.2f} -> {e[c]['variant']:.2f}" if c != "lerp" else f"{e[c]:.2f}"
                     for e in row["error_cm"].values()]
            acc = ([f"{row['all_given'][k][c]['base']:.3f} -> {row['all_given'][k][c]['variant']:.3f}"
                    for k in _MOTION] if c != "lerp" else [""] * len(_MOTION))
            lines.append(f"| {name} | {row['stores']} | {c} | " + " | ".join(cells + acc) + " |")
    return "\n".join(lines)


def compare(stores: list[str], variant: str, jobs: int) -> dict:
    """comparison() of every store, replayed as checked out and with ``variant``."""
    argvs = []
    for s in stores:
        argv, _ = load_store(s)
        if argv is None:
            raise SystemExit(f"replay_eval: {s} has no recorded pmg-eval arguments (format 1): record it again")
        argvs.append(replay_args(argv))
    tasks = [(s, v, a) for s, a in zip(stores, argvs) for v in (None, variant)]
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        evs = list(pool.map(lambda t: _replayed(*t), tasks))
    return comparison(list(zip(evs[0::2], evs[1::2])))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    p = argparse.ArgumentParser(prog="replay_eval.py", description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=("record", "replay", "compare"))
    p.add_argument("samples", nargs="+", help="the store (pickle), written by record, read by replay; "
                                              "compare: one or more stores")
    p.add_argument("--variant", help="a Python file run before replaying (patches the output stages)")
    p.add_argument("--jobs", type=int, help="compare: replays run at once (default 2)")
    p.add_argument("--json", help="compare: write the table's figures here")
    a = p.parse_args(argv[:cut])
    rest = argv[cut + 1:] if cut < len(argv) else None
    if a.mode != "compare" and len(a.samples) != 1:
        p.error(f"{a.mode} takes one store")
    if a.mode != "compare" and (a.json or a.jobs is not None):
        p.error("--json and --jobs are for compare (pmg-eval's own --json goes after --)")
    if a.variant and a.mode == "record":
        p.error("--variant is for replay and compare (record stores the network's samples)")
    if a.mode == "record":
        if rest is None:
            p.error("record: pmg-eval's arguments go after --")
        calls: list = []
        real_sample = sampler.sample_with
        sampler.sample_with = _recording(calls)
        try:
            rc = evaluate.main(rest)
        finally:
            sampler.sample_with = real_sample
        with open(a.samples[0], "wb") as f:
            pickle.dump({"format": FORMAT, "argv": rest, "calls": calls}, f)
        return rc
    if a.mode == "compare":
        if not a.variant:
            p.error("compare needs --variant")
        if rest is not None:
            p.error("compare replays each store with its recorded arguments: nothing goes after --")
        res = compare(a.samples, a.variant, a.jobs or 2)
        print(render_comparison(res, a.variant))
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
        return 0
    if rest is None:
        recorded, _ = load_store(a.samples[0])
        if recorded is None:
            p.error(f"{a.samples[0]} has no recorded pmg-eval arguments (format 1): give them after --")
        rest = replay_args(recorded)
    with replaying(a.samples[0]):
        if a.variant:
            runpy.run_path(a.variant)
        return evaluate.main(rest)


if __name__ == "__main__":
    sys.exit(main())
