"""Where the model's joint error against lerp's comes from, on any pmg-eval run.

pmg-eval gives one joint error per count of given frames. This script splits it, for
the model (every K run) and for lerp, by where a frame lies and by what it is made of:

- region: before the first given frame, between two, after the last;
- part: the root's XZ, and the pose around it (the joints less the root's XZ);
- the placements grouped by lerp's own error (``--bins``, cm): the motions that
  interpolation already gets close to, and those it does not (``--lerp-below CM`` keeps
  only the first kind, for the region table too).

It answers questions such as "does the model lose to lerp beyond the ends or between
the keyframes, in the root or in the pose, on easy placements or hard ones?". Each
cell is a mean over the frames that were not given, in cm; "frames" counts them, and
"share" is the region's part of all of them.

    python models/scripts/error_breakdown.py [--seeds N] [--json OUT] -- PMG-EVAL ARGS
    python models/scripts/error_breakdown.py --replay SAMPLES.pkl [--variant F.py] -- PMG-EVAL ARGS

``--seeds N`` pools N runs, pmg-eval's ``--seed S`` for S = 0..N-1 (new placements and
noise each, as models/scripts/unseen_eval.py does). ``--replay`` answers the network's
calls from a store of ``replay_eval.py record`` (same pmg-eval arguments; with
``--seeds``, ``{seed}`` in the path stands for S), so that a change of the output
stages is measured in seconds; ``--variant`` patches them first, as in replay_eval.py.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import runpy
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import replay_eval  # noqa: E402
from pmg import evaluate  # noqa: E402

REGIONS = ("before", "between", "after")
FLAT = np.array([1.0, 0.0, 1.0])  # the root's XZ


def frame_errors(motion: np.ndarray, real: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame (m): mean joint error, the root's XZ error, and the mean error of the
    pose around the root's XZ."""
    return {"joint": evaluate.joint_errors(motion, real).mean(1),
            "root_xz": np.linalg.norm((motion - real)[:, 0, [0, 2]], axis=-1),
            "pose": evaluate.joint_errors(motion - motion[:, :1] * FLAT, real - real[:, :1] * FLAT).mean(1)}


def regions(n: int, frames) -> np.ndarray:
    """Region index per frame (0 before the first given frame, 1 between, 2 after the
    last; -1 at a given frame)."""
    t = np.arange(n)
    frames = sorted(int(f) for f in frames)
    r = np.where(t < frames[0], 0, np.where(t > frames[-1], 2, 1))
    r[frames] = -1
    return r


def breakdown(placements, bins=(20.0, 35.0, 50.0), lerp_below: float | None = None) -> dict:
    """``placements``: dicts with "given" (count), "column" (e.g. "pmg_k3"), "frames",
    "motion" [N, 22, 3] and "real" [N, 22, 3]. Per given count and column (lerp added
    from the same keyframes): per region the frame count and mean errors (cm), and per
    bin of lerp's placement error the placements' mean errors and the model's share of
    wins. With ``lerp_below`` (cm) only the placements where lerp's error is below it."""
    sums: dict = {}
    groups: dict = {}
    seen = set()  # placements whose lerp is counted (K = 1 and 3 share theirs)
    edges = [0.0, *[float(b) for b in bins], float("inf")]
    for p in placements:
        real = np.asarray(p["real"], np.float64)
        n = len(real)
        fr = sorted(int(f) for f in p["frames"])
        reg = regions(n, fr)
        other = reg >= 0
        lerp = evaluate.lerp_baseline(n, fr, real[fr]).astype(np.float64)
        g = int(p["given"])
        errors = {col: frame_errors(mo, real) for col, mo in
                  ((p["column"], np.asarray(p["motion"], np.float64)), ("lerp", lerp))}
        scores = {col: float(e["joint"][other].mean()) for col, e in errors.items()}
        if lerp_below is not None and 100 * scores["lerp"] >= lerp_below:
            continue
        first = (g, tuple(fr), real.tobytes()) not in seen
        seen.add((g, tuple(fr), real.tobytes()))
        for col, e in errors.items():
            if col == "lerp" and not first:
                continue
            s = sums.setdefault(g, {}).setdefault(col, {})
            for i, name in enumerate(REGIONS):
                m = reg == i
                cell = s.setdefault(name, {"frames": 0, "joint": 0.0, "root_xz": 0.0, "pose": 0.0})
                cell["frames"] += int(m.sum())
                for k in ("joint", "root_xz", "pose"):
                    cell[k] += float(e[k][m].sum())
        lo = next(i for i in range(len(edges) - 1) if 100 * scores["lerp"] < edges[i + 1])
        key = f"{edges[lo]:g}-{edges[lo + 1]:g}"
        grp = groups.setdefault(g, {}).setdefault(p["column"], {}).setdefault(
            key, {"placements": 0, "lerp": 0.0, "model": 0.0, "wins": 0})
        grp["placements"] += 1
        grp["lerp"] += 100 * scores["lerp"]
        grp["model"] += 100 * scores[p["column"]]
        grp["wins"] += int(scores[p["column"]] < scores["lerp"])
    out = {}
    for g in sorted(sums):
        cols = {}
        for col, s in sums[g].items():
            total = sum(s[r]["frames"] for r in REGIONS)
            cols[col] = {r: {"frames": s[r]["frames"], "share": round(s[r]["frames"] / total, 3) if total else None,
                             **{k: (round(100 * s[r][k] / s[r]["frames"], 2) if s[r]["frames"] else None)
                                for k in ("joint", "root_xz", "pose")}} for r in REGIONS}
        by_lerp = {col: {k: {"placements": v["placements"], "lerp": round(v["lerp"] / v["placements"], 2),
                             "model": round(v["model"] / v["placements"], 2),
                             "model_wins": round(v["wins"] / v["placements"], 2)} for k, v in grp.items()}
                   for col, grp in groups.get(g, {}).items()}
        out[f"given_{g}"] = {"regions": cols, "by_lerp_error": by_lerp}
    return out


def render(res: dict) -> str:
    lines = []
    for gk, r in res.items():
        lines.append(f"## {gk.replace('_', ' ')} frames")
        lines.append("| column | region | frames | share | joint | root XZ | pose |")
        lines.append("|---|---|---|---|---|---|---|")
        for col, regs in sorted(r["regions"].items(), key=lambda kv: kv[0] == "lerp"):
            for name in REGIONS:
                c = regs[name]
                lines.append(f"| {col} | {name} | {c['frames']} | {c['share']} | {c['joint']} | {c['root_xz']} | "
                             f"{c['pose']} |")
        lines.append("")
        lines.append("| column | lerp's error (cm) | placements | lerp | model | model wins |")
        lines.append("|---|---|---|---|---|---|")
        for col, grp in r["by_lerp_error"].items():
            for k, v in sorted(grp.items(), key=lambda kv: float(kv[0].split("-")[0])):
                lines.append(f"| {col} | {k} | {v['placements']} | {v['lerp']} | {v['model']} | {v['model_wins']} |")
        lines.append("")
    return "\n".join(lines)


def _capture(placements: list):
    """pmg.evaluate.evaluate's generations and the real clips, from inside its loop:
    pmg-eval scores each generation with ``score(g, col, motion[other], real)``, which
    gives neither the whole motion nor the frames, so this wraps the calls that do:
    ``given_frames``, the model's ``generate``, and ``load_clips`` (its clips say which
    one is being scored when their joints are read)."""
    real_given, real_generate = evaluate.given_frames, evaluate.EvalModel.generate
    state = {}

    def given_frames(n_frames, count, seed, clip_index, placement="random"):
        fr = real_given(n_frames, count, seed, clip_index, placement)
        state["frames"] = fr
        return fr

    def generate(self, text, n_frames, keyframes, stages, steps, guidance, seed):
        out = real_generate(self, text, n_frames, keyframes, stages, steps, guidance, seed)
        frames, clip = list(state.get("frames", [])), state.get("clip")
        if (keyframes and clip is not None and [int(f) for f, _ in keyframes] == frames
                and all(np.array_equal(np.asarray(j), clip[f]) for f, j in keyframes)):
            placements.append({"given": len(keyframes), "column": f"pmg_k{stages}", "frames": frames,
                               "motion": np.asarray(out), "real": clip})
        return out

    real_load = evaluate.load_clips

    def load_clips(*a, **k):
        clips, eligible = real_load(*a, **k)
        return [_Tracked(c, state) for c in clips], eligible

    return (given_frames, generate, load_clips), (real_given, real_generate, real_load)


class _Tracked:
    """A TestClip whose ``joints`` access records the clip as the one being scored."""

    def __init__(self, clip, state):
        self._clip, self._state = clip, state
        self.id, self.caption = clip.id, clip.caption

    @property
    def joints(self):
        self._state["clip"] = self._clip.joints
        return self._clip.joints


def collect(eval_args: list[str], seeds: int | None = None, replay: str | None = None,
            variant: str | None = None) -> list[dict]:
    """Every placement pmg-eval scores with keyframes ({"given", "column", "frames",
    "motion", "real"}), over the runs of ``--seed 0..seeds-1`` (or the one run of
    ``eval_args``); ``replay`` answers the network's calls from a store ({seed} in the
    path: the run's seed), after ``variant`` has run."""
    runs = [None] if seeds is None else list(range(seeds))
    placements: list = []
    patched, real = _capture(placements)
    evaluate.given_frames, evaluate.EvalModel.generate, evaluate.load_clips = patched
    try:
        if variant:
            runpy.run_path(variant)
        for seed in runs:
            store = replay.replace("{seed}", str(seed)) if replay else None
            with replay_eval.replaying(store) if store else contextlib.nullcontext():
                evaluate.main(eval_args + ([] if seed is None else ["--seed", str(seed)]))
    finally:
        evaluate.given_frames, evaluate.EvalModel.generate, evaluate.load_clips = real
    return placements


def runs_parser(prog: str, description: str, argv: list[str]) -> tuple[argparse.ArgumentParser, list[str], list[str]]:
    """(a parser with --seeds and --replay, the script's own arguments, pmg-eval's) for a
    script that runs pmg-eval as ``collect`` does: pmg-eval's arguments follow ``--``."""
    if "--" not in argv:
        raise SystemExit(f"{prog}: pmg-eval's arguments go after --")
    cut = argv.index("--")
    p = argparse.ArgumentParser(prog=f"{prog}.py", description=description)
    p.add_argument("--seeds", type=int, help="pool pmg-eval runs with --seed 0..N-1")
    p.add_argument("--replay", help="a store of replay_eval.py record: answer the network's calls from it "
                                    "({seed} in the path: the run's seed)")
    return p, argv[:cut], argv[cut + 1:]


def check_seeds(prog: str, seeds: int | None, eval_args: list[str]) -> None:
    """--seeds, if given, is at least 1, and pmg-eval's own --seed is then not given."""
    if seeds is not None and (seeds < 1 or "--seed" in eval_args):
        raise SystemExit(f"{prog}: --seeds must be >= 1 and sets pmg-eval's --seed itself")


def main(argv: list[str] | None = None) -> int:
    p, own, eval_args = runs_parser("error_breakdown", __doc__.split("\n\n")[0],
                                    list(sys.argv[1:] if argv is None else argv))
    p.add_argument("--variant", help="with --replay: a Python file run first (patches the output stages)")
    p.add_argument("--bins", default="20,35,50", help="edges (cm) of lerp's placement error (default 20,35,50)")
    p.add_argument("--lerp-below", type=float, help="only the placements where lerp's error is below this (cm)")
    p.add_argument("--json", help="write the breakdown here too")
    a = p.parse_args(own)
    if a.variant and not a.replay:
        raise SystemExit("error_breakdown: --variant needs --replay")
    try:
        bins = tuple(float(b) for b in a.bins.split(","))
    except ValueError:
        raise SystemExit(f"error_breakdown: --bins must be comma-separated numbers, got {a.bins!r}") from None
    check_seeds("error_breakdown", a.seeds, eval_args)
    res = breakdown(collect(eval_args, a.seeds, a.replay, a.variant), bins, a.lerp_below)
    print(render(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
