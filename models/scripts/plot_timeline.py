"""Draws a long motion from a /v1/generate response (JSON with joints): the root path
seen from above, root and foot heights, and the all-joint acceleration over time, with
the windows' seams marked. Usage: plot_timeline.py RESPONSE.json OUT.png
"""

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

FEET = (7, 10, 8, 11)  # left ankle, left foot, right ankle, right foot


def main(path, out):
    r = json.load(open(path))
    j = np.asarray(r["samples"][0]["joints"], dtype=np.float64)  # [T, 22, 3]
    fps = r["fps"]
    seams = [w["start"] + w["context"] for w in r["windows"][1:]]
    bounds = np.cumsum([0] + [w["frames"] - w["context"] for w in r["windows"]])
    acc = np.linalg.norm(j[2:] - 2 * j[1:-1] + j[:-2], axis=-1).mean(-1) * fps * fps
    t = np.arange(len(j)) / fps

    fig, ax = plt.subplots(3, 1, figsize=(11, 11), gridspec_kw={"height_ratios": [2, 1, 1]})
    segs = [w["segment"] for w in r["windows"]]
    for k, w in enumerate(r["windows"]):
        lo, hi = bounds[k], bounds[k + 1]
        ax[0].plot(j[lo:hi, 0, 0], j[lo:hi, 0, 2], color=f"C{segs[k]}", lw=1.2)
    ax[0].plot(j[seams, 0, 0], j[seams, 0, 2], "k|", ms=12, label="window seams")
    for k in r["samples"][0]["keyframes"]:
        f = k["frame"]
        ax[0].plot(j[f, 0, 0], j[f, 0, 2], "r*", ms=10)
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x (m)")
    ax[0].set_ylabel("z (m)")
    ax[0].set_title(f"root path from above, {len(j)} frames, {len(r['windows'])} windows (colour: segment)")
    ax[0].legend(loc="best")

    ax[1].plot(t, j[:, 0, 1], label="root height", color="k")
    for i, f in enumerate(FEET):
        ax[1].plot(t, j[:, f, 1], lw=0.7, label=["L ankle", "L foot", "R ankle", "R foot"][i])
    ax[1].set_ylabel("height (m)")
    ax[1].legend(loc="upper right", ncol=5, fontsize=8)

    ax[2].plot(t[1:-1], acc, lw=0.7, color="C0")
    for s in seams:
        ax[2].axvline(s / fps, color="k", lw=0.5, ls=":")
    inside = np.ones(len(acc), bool)
    for s in seams:
        inside[max(s - 2, 0) : s] = False  # acc[t-1] is frame t's
    ax[2].axhline(acc[inside].mean(), color="C1", lw=1, label=f"mean inside windows {acc[inside].mean():.1f}")
    ax[2].set_ylabel("all-joint acceleration (m/s^2)")
    ax[2].set_xlabel("time (s); dotted: seams")
    ax[2].legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(out, dpi=80)


if __name__ == "__main__":
    main(*sys.argv[1:3])
