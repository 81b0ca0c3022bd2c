"""A picture of the foot lock's steps (``pmg.footlock.steps``) against the glide before them.

A foot planted at two keyframes that stand apart used to glide along the floor from the
one keyframe's position to the other's; now it steps. This script runs pmg-eval twice on
the same samples, with the output stages as checked out and with ``pmg.footlock.steps``
finding no step, and draws, for one placement, the ball of each foot: its height and its
horizontal speed over time, real take (black), without the steps (blue) and with them
(red), keyframes as red lines. It prints, per placement pooled, the planted-foot slide
(``pmg.evaluate.planted_foot_slide``) of the three.

    python models/scripts/steps_figure.py --out PNG [--given N] [--index I] [--replay STORE] -- PMG-EVAL ARGS

Without ``--index`` the placement with ``--given`` keyframes (default 4) whose balls the
steps moved farthest is drawn. ``--replay`` answers the network's calls from a store of
``replay_eval.py record`` (the same pmg-eval arguments), so both runs see the same samples
without sampling again; without it, pmg-eval's seeded runs give the same samples twice.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import error_breakdown  # noqa: E402
from pmg import evaluate, footlock  # noqa: E402
from pmg.motion import FPS  # noqa: E402

BALLS = ((10, "left"), (11, "right"))


def without_steps(eval_args: list[str], replay: str | None) -> list[dict]:
    """error_breakdown.collect's placements with pmg.footlock.steps finding none."""
    real = footlock.steps
    footlock.steps = lambda contact, joints, given: [[] for _ in footlock.LEGS]
    try:
        return error_breakdown.collect(eval_args, None, replay)
    finally:
        footlock.steps = real


def moved(a: dict, b: dict) -> float:
    """How far (m) the steps moved a ball of one placement at some frame."""
    return float(np.abs(a["motion"][:, [10, 11]] - b["motion"][:, [10, 11]]).max())


def draw(glide: dict, step: dict, out: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    real = step["real"]
    t = np.arange(len(real)) / FPS
    fig, ax = plt.subplots(2, 2, figsize=(12, 6.5), sharex=True)
    for col, (j, side) in enumerate(BALLS):
        for name, x, c in (("real", real, "k"), ("glide (before)", glide["motion"], "C0"),
                           ("steps", step["motion"], "C3")):
            ax[0, col].plot(t, x[:, j, 1], c, label=name)
            speed = np.r_[0.0, np.linalg.norm(np.diff(x[:, j][:, [0, 2]], axis=0), axis=1) * FPS]
            ax[1, col].plot(t, speed, c)
        ax[0, col].set_title(f"{side} ball of the foot: height (m)")
        ax[1, col].set_title(f"{side} ball: horizontal speed (m/s)")
        ax[1, col].set_xlabel("s")
        for a in ax[:, col]:
            for f in step["frames"]:
                a.axvline(f / FPS, color="r", lw=0.6)
    ax[0, 0].legend()
    fig.tight_layout()
    fig.savefig(out, dpi=80)


def main(argv: list[str] | None = None) -> int:
    p, own, eval_args = error_breakdown.runs_parser("steps_figure", __doc__.split("\n\n")[0],
                                                    list(sys.argv[1:] if argv is None else argv))
    p.add_argument("--out", required=True, help="the PNG to write")
    p.add_argument("--given", type=int, default=4, help="draw a placement with this many keyframes (default 4)")
    p.add_argument("--index", type=int, help="the placement to draw, among those with --given keyframes "
                                             "(default: the one the steps changed most)")
    a = p.parse_args(own)
    if a.seeds is not None:
        p.error("--seeds: one pmg-eval run is drawn (give pmg-eval's own --seed after --)")
    with contextlib.redirect_stdout(sys.stderr):  # pmg-eval's own report: not this script's
        step = error_breakdown.collect(eval_args, None, a.replay)
        glide = without_steps(eval_args, a.replay)
    if len(step) != len(glide) or any(list(s["frames"]) != list(g["frames"]) for s, g in zip(step, glide)):
        raise SystemExit("steps_figure: the two runs scored different placements: give pmg-eval a --seed")
    pick = [i for i, s in enumerate(step) if s["given"] == a.given]
    if not pick:
        raise SystemExit(f"steps_figure: no placement with {a.given} keyframes")
    if a.index is not None and not 0 <= a.index < len(pick):
        raise SystemExit(f"steps_figure: --index must be in 0..{len(pick) - 1}")
    i = pick[a.index] if a.index is not None else max(pick, key=lambda k: moved(glide[k], step[k]))
    changed = sum(moved(g, s) > 1e-3 for g, s in zip(glide, step))
    print(f"placements: {len(step)}, changed by the steps: {changed}; drawn: {i} "
          f"(keyframes {list(step[i]['frames'])}, {moved(glide[i], step[i]):.2f} m)")
    for name, runs in (("real", [s["real"] for s in step]), ("glide (before)", [g["motion"] for g in glide]),
                       ("steps", [s["motion"] for s in step])):
        s = evaluate.planted_foot_slide(runs)
        print(f"  {name}: planted-foot slide {s['speed']:.3f} m/s, {100 * s['share_fast']:.1f}% of planted pairs "
              f"over {evaluate.SLIDE_SPEED:g} m/s")
    draw(glide[i], step[i], a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
