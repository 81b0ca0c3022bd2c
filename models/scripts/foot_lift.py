"""When a foot planted at a given frame lifts: the real take against the model, on any
pmg-eval run.

At each given frame where a foot's ball joint (HumanML3D joint 10 or 11) is below
``--height`` (5 cm, pmg-eval's planted height), count the frames until that foot first
rises above it, in the real take and in the model's motion, looking no further than the
next given frame (the end of the clip after the last). A foot that stays down in either
is left out. The table gives, per count of given frames and column, how many planted
feet were timed, the median and mean frames to lift (real, model), and the share where
the model lifts more than ``--slack`` frames (3, 0.15 s) later or earlier than the take.

    python models/scripts/foot_lift.py [--seeds N] [--replay SAMPLES.pkl] -- PMG-EVAL ARGS

``--seeds`` and ``--replay`` work as in error_breakdown.py (whose runs this reuses): a
store of ``replay_eval.py record`` answers the network's calls, so a run takes seconds.
"""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import error_breakdown  # noqa: E402
from pmg import evaluate  # noqa: E402  (on the path error_breakdown puts pmg on)

BALLS = (10, 11)


def lift_frames(x: np.ndarray, a: int, end: int, foot: int, height: float) -> int | None:
    """Frames after ``a`` until joint ``foot`` of x [n, 22, 3] is at ``height`` or above,
    looking at a+1..end; None when it stays below."""
    up = np.nonzero(x[a + 1:end + 1, foot, 1] >= height)[0]
    return int(up[0]) + 1 if len(up) else None


def timing(placements: list[dict], height: float = evaluate.PLANT_HEIGHT, slack: int = 3) -> dict:
    """{"given_G": {column: {"feet", "real_median", "real_mean", "model_median",
    "model_mean", "later", "earlier"}}} over the placements of error_breakdown.collect."""
    pairs: dict = {}
    for p in placements:
        m, r, fr = p["motion"], p["real"], [int(f) for f in p["frames"]]
        ends = dict(zip(fr[:-1], fr[1:]))
        for a in fr:
            for foot in BALLS:
                if r[a, foot, 1] >= height:
                    continue
                end = ends.get(a, len(r) - 1)
                lr, lm = lift_frames(r, a, end, foot, height), lift_frames(m, a, end, foot, height)
                if lr is not None and lm is not None:
                    pairs.setdefault(f"given_{p['given']}", {}).setdefault(p["column"], []).append((lr, lm))
    out: dict = {}
    for g in sorted(pairs, key=lambda k: int(k.split("_")[1])):
        out[g] = {}
        for col, v in sorted(pairs[g].items()):
            real, model = np.array(v, dtype=float).T
            out[g][col] = {"feet": len(v), "real_median": float(np.median(real)), "real_mean": round(float(real.mean()), 2),
                           "model_median": float(np.median(model)), "model_mean": round(float(model.mean()), 2),
                           "later": round(float(np.mean(model - real > slack)), 3),
                           "earlier": round(float(np.mean(real - model > slack)), 3)}
    return out


def render(res: dict, slack: int) -> str:
    lines = [f"frames until a foot planted at a given frame lifts (later / earlier: by more than {slack} frames)", "",
             "| given | column | feet | real median | real mean | model median | model mean | later | earlier |",
             "|---|---|---|---|---|---|---|---|---|"]
    for g, cols in res.items():
        for col, v in cols.items():
            lines.append(f"| {g.split('_')[1]} | {col} | {v['feet']} | {v['real_median']:g} | {v['real_mean']} | "
                         f"{v['model_median']:g} | {v['model_mean']} | {v['later']} | {v['earlier']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p, own, eval_args = error_breakdown.runs_parser("foot_lift", __doc__.split("\n\n")[0],
                                                    list(sys.argv[1:] if argv is None else argv))
    p.add_argument("--height", type=float, default=evaluate.PLANT_HEIGHT,
                   help=f"planted below this ball height (m, default pmg-eval's {evaluate.PLANT_HEIGHT:g})")
    p.add_argument("--slack", type=int, default=3, help="frames of difference counted as on time (default 3)")
    p.add_argument("--json", help="write the table here too")
    a = p.parse_args(own)
    error_breakdown.check_seeds("foot_lift", a.seeds, eval_args)
    if not a.height > 0 or a.slack < 0:
        raise SystemExit("foot_lift: --height must be positive and --slack at least 0")
    with contextlib.redirect_stdout(sys.stderr):  # pmg-eval's own report: not the table
        placements = error_breakdown.collect(eval_args, a.seeds, a.replay)
    res = timing(placements, a.height, a.slack)
    print(render(res, a.slack))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
