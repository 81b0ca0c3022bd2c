"""The paper's distribution measurements on our data (issue 12): real test motions and the
model's, embedded by our evaluator (pmg.evaluator), scored with pmg.quality, for the
ablation tables (given frames, stages K, guidance, steps), over replications with 95% CIs.

    pmg-quality --bundle models/bundles/default --evaluator models/evaluator/bandai/checkpoint.pt \
        --data models/data/bandai --results docs/results.md
    pmg-quality --compare "tau 0=a.json" "tau 0.3=b.json" --title "..." --block quality-tau \
        --results docs/results.md      # rows of earlier runs (--json) side by side, one block

Protocol. A replication r draws ``--samples`` test samples (seeded by r; the same draw for
every setting, so the rows are paired). For each: its first caption, its own length, and g
given frames (0, 1, 2 or 4) at seeded positions of it, taken from the real motion. The
model generates one motion per sample through the shipped path (``EvalModel.generate``:
the Python reference sampler on the bundle's ONNX graphs, output stages included). Real
and generated joints both go through ``pmg.motion.joints_to_hml`` to the 263 features the
evaluator reads. Per replication and row: FID against every real test motion,
R-precision top-1/2/3 (pools of 32), MM-Dist, diversity (300 pairs, or as many as there
are samples), multimodality (``--mm-texts`` samples x ``--mm-count`` extra motions each),
AVE_root and AVE_joints against each sample's own real motion (both put in their first
frame's facing, root at the origin). The real row scores the drawn real motions the same
way (its FID is the sampling floor, not 0). Every figure: mean and 95% CI half-width over
the replications (pmg.quality.mean_ci).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from pmg import motion as M
from pmg import quality as Q
from pmg.evaluate import given_frames, load_model, replace_block

BLOCK = "quality"  # the block of docs/results.md this command owns
TABLES = {
    # name: (what varies, its values, the fixed settings)
    "given": ("given", [0, 1, 2, 4], {"stages": 3}),
    "stages": ("stages", [1, 2, 3, 5], {"given": 1}),
    "guidance": ("guidance", [1.0, 2.0, 3.0, 5.0], {"given": 1, "stages": 3}),
    "steps": ("steps", [5, 10, 20], {"given": 1, "stages": 3}),
}
METRICS = ("fid", "r1", "r2", "r3", "mm_dist", "diversity", "multimodality", "ave_root", "ave_joints")


@dataclass
class Item:
    name: str
    caption: str
    joints: np.ndarray  # real joints [N, 22, 3]


def load_items(root: str | Path, split: str = "test", min_frames: int = 40, max_frames: int = 196) -> list[Item]:
    """Every sample of the split (pmg.data.build_samples' rules) with its real joints."""
    from pmg.data import build_samples

    root = Path(root)
    samples, clips, _ = build_samples(root, split, min_frames=min_frames)
    out = []
    for s in samples:
        if s.length > max_frames:
            continue
        jp = root / "new_joints" / f"{s.clip}.npy"
        j = np.load(jp).astype(np.float32) if jp.is_file() else None
        if j is None or len(j) != len(clips[s.clip]):
            j = M.hml_to_joints(clips[s.clip])
        out.append(Item(s.name, s.captions[0], j[s.start:s.end]))
    return out


def canonical(joints: np.ndarray) -> np.ndarray:
    """Root of frame 0 at the XZ origin, frame 0 facing +Z (for AVE: variances per axis)."""
    j = np.asarray(joints, np.float64)
    f = M.facing_direction(j[0])
    yaw = np.arctan2(f[0], f[2])
    c, s = np.cos(-yaw), np.sin(-yaw)  # the Y rotation by -yaw takes f to +Z
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return (j - j[0, 0] * np.array([1.0, 0.0, 1.0])) @ rot.T


def score(emb: np.ndarray, text_emb: np.ndarray, real_all: np.ndarray, joints: Sequence[np.ndarray],
          real_joints: Sequence[np.ndarray], mm_groups: Sequence[np.ndarray] | None,
          rng: np.random.Generator) -> dict:
    r = Q.retrieval_scores(emb, text_emb, rng)
    av = Q.ave([canonical(j) for j in joints], [canonical(j) for j in real_joints])
    return {"fid": Q.fid(emb, real_all), "r1": r["r_precision"][0], "r2": r["r_precision"][1],
            "r3": r["r_precision"][2], "mm_dist": r["mm_dist"], "diversity": Q.diversity(emb, rng),
            "multimodality": Q.multimodality(mm_groups, rng) if mm_groups else None, **av}


def run(model, evaluator, items: Sequence[Item], *, tables: Sequence[str], replications: int, samples: int,
        mm_texts: int, mm_count: int, defaults: dict, log=print) -> dict:
    from pmg.evaluator import PooledText

    text = PooledText()
    real_all = evaluator.embed_motions([M.joints_to_hml(it.joints) for it in items])  # row i: items[i]
    settings: list[dict] = []
    for t in tables:
        key, values, fixed = TABLES[t]
        for v in values:
            s = {"given": 1, "stages": defaults["stages"], "steps": defaults["steps"],
                 "guidance": defaults["guidance"], **fixed, key: v}
            if s not in settings:
                settings.append(s)
    raw: dict[str, list[dict]] = {"real": []}
    t0 = time.time()
    for r in range(replications):
        rng = np.random.default_rng([r, 12])
        pick = sorted(rng.choice(len(items), size=min(samples, len(items)), replace=False).tolist())
        chosen = [items[i] for i in pick]
        text_emb = evaluator.embed_texts(text([it.caption for it in chosen]))
        real_j = [it.joints for it in chosen]
        raw["real"].append(score(real_all[pick], text_emb, real_all, real_j, real_j, None, np.random.default_rng([r, 1])))
        for s in settings:
            name = setting_name(s)
            gen, groups = [], []
            for k, (i, it) in enumerate(zip(pick, chosen)):
                n = len(it.joints)
                frames = given_frames(n, s["given"], r, i) if s["given"] else []
                kf = [(f, it.joints[f]) for f in frames]
                seeds = [1000 * r + k] + ([10**6 + 1000 * r + 10 * k + m for m in range(mm_count)]
                                          if k < mm_texts else [])
                motions = [model.generate(it.caption, n, kf, s["stages"], s["steps"], s["guidance"], sd)
                           for sd in seeds]
                gen.append(motions[0])
                if len(motions) > 1:
                    groups.append(evaluator.embed_motions([M.joints_to_hml(j) for j in motions]))
            emb = evaluator.embed_motions([M.joints_to_hml(j) for j in gen])
            raw.setdefault(name, []).append(
                score(emb, text_emb, real_all, gen, real_j, groups, np.random.default_rng([r, 1])))
            log(f"pmg-quality: replication {r + 1}/{replications}, {name}: "
                + ", ".join(f"{m} {raw[name][-1][m]:.3f}" for m in ("fid", "r1", "ave_root") if raw[name][-1][m] is not None)
                + f" ({time.time() - t0:.0f} s)")
    summary = {name: {m: Q.mean_ci([x[m] for x in rows]) for m in METRICS} for name, rows in raw.items()}
    return {"settings": settings, "raw": raw, "summary": summary, "real_test_motions": len(items),
            "seconds": round(time.time() - t0, 1)}


def setting_name(s: dict) -> str:
    return f"g{s['given']}_k{s['stages']}_s{s['steps']}_w{s['guidance']:g}"


# --------------------------------------------------------------------------------------------
# docs/results.md
# --------------------------------------------------------------------------------------------


def _cell(c: dict, nd: int = 3) -> str:
    if c["mean"] is None:
        return "-"
    return f"{c['mean']:.{nd}f}" + (f" ± {c['ci95']:.{nd}f}" if c["ci95"] is not None else "")


def _setting_of(res: dict, table: str, value) -> str:
    """The name of the setting that is `table`'s row for `value`."""
    key, _, fixed = TABLES[table]
    st = next(x for x in res["settings"] if all(x[k] == fv for k, fv in {**fixed, key: value}.items()))
    return setting_name(st)


def _row_of(res: dict, table: str, value) -> dict:
    return res["summary"][_setting_of(res, table, value)]


def _lower(a: dict, b: dict) -> bool | None:
    """Whether a's mean is below b's with the two 95% intervals apart (None: not measured)."""
    if a["mean"] is None or b["mean"] is None:
        return None
    return a["mean"] + (a["ci95"] or 0.0) < b["mean"] - (b["ci95"] or 0.0)


def verdicts(res: dict) -> list[str]:
    """The paper's claims, each with the figures that decide it here: "holds" when the two
    rows' 95% intervals are apart in the claimed direction, else "not shown"."""
    out = []
    tables = res["config"]["tables"]
    claims = []
    if "given" in tables:
        claims += [("more given frames lower FID (Table VII)", "given", 4, 0, "fid"),
                   ("more given frames lower AVE_root (Table VII)", "given", 4, 0, "ave_root")]
    if "stages" in tables:
        claims += [("K = 3 stages beat K = 1 on FID (Table V)", "stages", 3, 1, "fid"),
                   ("K = 3 stages beat K = 1 on AVE_root (Table V)", "stages", 3, 1, "ave_root")]
    for text, table, better, worse, metric in claims:
        a, b = _row_of(res, table, better)[metric], _row_of(res, table, worse)[metric]
        ok = _lower(a, b)
        word = {True: "**holds**", False: "**not shown**", None: "not measured"}[ok]
        out.append(f"- {text}: {word} ({TABLES[table][0]} {better:g}: {_cell(a, 4)}; "
                   f"{TABLES[table][0]} {worse:g}: {_cell(b, 4)}).")
    return out


def render(res: dict) -> str:
    s = res["summary"]
    cfg = res["config"]
    lines = [f"<!-- keep:{BLOCK} -->", "## Distribution metrics and the paper's ablations (issue 12)", "",
             f"Command: `{cfg['command']}` ({res['seconds'] / 60:.0f} min, {cfg['machine']}). Evaluator: "
             f"`{cfg['evaluator']}` (its own scores below). Model: `{cfg['model_id']}`"
             + (f" at training step {cfg['model_steps']:,}" if cfg.get("model_steps") else "") + ". "
             f"{cfg['replications']} replications of {cfg['samples']} test samples each "
             f"(the paper uses 20 replications of the whole test set; this is what the CPU allows), "
             f"mean ± 95% CI half-width. Motions from the Python reference sampler on the bundle's "
             f"ONNX graphs (the service computes the same). Multimodality: {cfg['mm_texts']} texts x "
             f"{cfg['mm_count']} motions. AVE in m^2. Definitions: `pmg/quality.py`, protocol: "
             f"`pmg/ablations.py`.", ""]
    ev = cfg.get("evaluator_scores") or {}
    if ev:
        rp = ev.get("r_precision") or [None] * 3
        lines += ["**The evaluator** (`pmg-train-evaluator`, test split, first caption of each sample): "
                  f"R-precision top-1/2/3 {rp[0]:.3f} / {rp[1]:.3f} / {rp[2]:.3f} (chance 0.031 / 0.063 / 0.094), "
                  f"MM-Dist {ev['mm_dist']:.3f}, FID between two random halves of the real test motions "
                  f"{ev['fid_real_halves']:.4f}.", ""]
    head = "| row | FID ↓ | R-top1 ↑ | R-top3 ↑ | MM-Dist ↓ | Diversity → | MModality | AVE_root ↓ | AVE_joints ↓ |"
    sep = "|---|---|---|---|---|---|---|---|---|"

    def row(label, name):
        c = s[name]
        return (f"| {label} | {_cell(c['fid'])} | {_cell(c['r1'])} | {_cell(c['r3'])} | {_cell(c['mm_dist'])} | "
                f"{_cell(c['diversity'])} | {_cell(c['multimodality'])} | {_cell(c['ave_root'], 4)} | "
                f"{_cell(c['ave_joints'], 4)} |")

    titles = {"given": "Given frames (Table VII's trend), K = 3", "stages": "Stages K (Table V's trend), 1 given frame",
              "guidance": "Guidance, 1 given frame, K = 3", "steps": "Sampler steps, 1 given frame, K = 3"}
    for t in cfg["tables"]:
        key, values, fixed = TABLES[t]
        lines += [f"**{titles[t]}**", "", head, sep, row("real", "real")]
        for v in values:
            lines.append(row(f"{key} = {v:g}", _setting_of(res, t, v)))
        lines.append("")
    if cfg.get("figure"):
        lines += [f"![FID and AVE_root against given frames and stages]({cfg['figure']})", ""]
    said = verdicts(res)
    if said:
        lines += ["**The paper's claims on our data** (holds: the two rows' 95% intervals are apart in the "
                  "claimed direction):", "", *said, ""]
    lines += [f"<!-- /keep:{BLOCK} -->"]
    return "\n".join(lines) + "\n"


def render_comparison(runs: dict[str, dict], title: str, block: str, note: str = "") -> str:
    """Rows of several runs (label -> pmg-quality's JSON) in one table: every setting the
    runs share, each run's row under it, with the real row of the first."""
    labels = list(runs)
    first = runs[labels[0]]
    shared = [st for st in first["settings"] if all(st in r["settings"] for r in runs.values())]
    head = "| setting | run | FID ↓ | R-top1 ↑ | MM-Dist ↓ | Diversity → | MModality | AVE_root ↓ |"
    lines = [f"<!-- keep:{block} -->", f"### {title}", ""]
    if note:
        lines += [note, ""]
    lines += [head, "|---|---|---|---|---|---|---|---|"]

    def row(setting, label, c):
        return (f"| {setting} | {label} | {_cell(c['fid'])} | {_cell(c['r1'])} | {_cell(c['mm_dist'])} | "
                f"{_cell(c['diversity'])} | {_cell(c['multimodality'])} | {_cell(c['ave_root'], 4)} |")

    lines.append(row("real", labels[0], first["summary"]["real"]))
    for st in shared:
        name = setting_name(st)
        for label in labels:
            what = f"{st['given']} given, K = {st['stages']}, {st['steps']} steps, guidance {st['guidance']:g}"
            lines.append(row(what, label, runs[label]["summary"][name]))
    lines += ["", "Commands: " + "; ".join(f"{label}: `{r['config']['command']}`" for label, r in runs.items()),
              "", f"<!-- /keep:{block} -->"]
    return "\n".join(lines) + "\n"


def write_figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = res["summary"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, t in zip(axes, ("given", "stages")):
        if t not in res["config"]["tables"]:
            ax.set_visible(False)
            continue
        key, values, _ = TABLES[t]
        names = [_setting_of(res, t, v) for v in values]
        for metric, color, axis in (("fid", "tab:blue", ax), ("ave_root", "tab:red", ax.twinx())):
            m = [s[n][metric]["mean"] for n in names]
            e = [s[n][metric]["ci95"] or 0.0 for n in names]
            axis.errorbar(values, m, yerr=e, color=color, marker="o", capsize=3, label=metric)
            axis.axhline(s["real"][metric]["mean"], color=color, ls=":", lw=1)
            axis.set_ylabel(metric + (" (m^2)" if metric == "ave_root" else ""), color=color)
        ax.set_xlabel("given frames" if t == "given" else "stages K")
        ax.set_xticks(values)
        ax.set_title(f"FID (blue) and AVE_root (red) vs {'given frames' if t == 'given' else 'K'}; dotted: real")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    from pmg.evaluator import load_evaluator

    p = argparse.ArgumentParser(prog="pmg-quality", description=__doc__.splitlines()[0])
    p.add_argument("--bundle")
    p.add_argument("--evaluator", help="pmg-train-evaluator's checkpoint.pt")
    p.add_argument("--data", help="dataset root with a test split")
    p.add_argument("--compare", nargs="+", metavar="LABEL=JSON",
                   help="no generation: put the rows of earlier runs' --json side by side (with --results)")
    p.add_argument("--title", default="Comparison", help="with --compare: the table's title")
    p.add_argument("--note", default="", help="with --compare: a sentence under the title")
    p.add_argument("--block", default=BLOCK + "-compare", help="with --compare: the block of --results it owns")
    p.add_argument("--split", default="test")
    p.add_argument("--tables", default="given,stages,guidance,steps")
    p.add_argument("--replications", type=int, default=3)
    p.add_argument("--samples", type=int, default=96, help="test samples per replication (>= 32 for R-precision)")
    p.add_argument("--mm-texts", type=int, default=8)
    p.add_argument("--mm-count", type=int, default=4)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", default=None, help="write the whole result here")
    p.add_argument("--results", default=None, help="markdown file whose quality block is (re)written")
    p.add_argument("--figure", default=None, help="PNG of FID and AVE_root against given frames and K")
    a = p.parse_args(argv)
    if a.compare:
        runs = {}
        for spec in a.compare:
            label, sep, path = spec.partition("=")
            if not sep or not Path(path).is_file():
                p.error(f"--compare: {spec!r} is not LABEL=JSON with an existing file")
            runs[label] = json.loads(Path(path).read_text())
        text = render_comparison(runs, a.title, a.block, a.note)
        if a.results:
            path = Path(a.results)
            old = path.read_text(encoding="utf-8") if path.is_file() else ""
            path.write_text(replace_block(old, text, a.block), encoding="utf-8")
        print(text)
        return 0
    missing = [f"--{k}" for k in ("bundle", "evaluator", "data") if not getattr(a, k)]
    if missing:
        p.error(f"{', '.join(missing)} required (or --compare)")
    tables = [t.strip() for t in a.tables.split(",") if t.strip()]
    bad = [t for t in tables if t not in TABLES]
    if bad:
        p.error(f"--tables: unknown {bad}; known: {', '.join(TABLES)}")
    model = load_model(bundle=a.bundle, threads=a.threads)
    ev_path = Path(a.evaluator)
    evaluator = load_evaluator(ev_path)
    items = load_items(a.data, a.split, max_frames=model.max_frames)
    res = run(model, evaluator, items, tables=tables, replications=a.replications, samples=a.samples,
              mm_texts=a.mm_texts, mm_count=a.mm_count, defaults=model.defaults, log=lambda m: print(m, file=sys.stderr))
    scores_file = ev_path.parent / "scores.json"
    res["config"] = {"command": "pmg-quality " + shlex.join(sys.argv[1:] if argv is None else list(argv)),
                     "bundle": a.bundle, "model_id": model.model_id, "model_steps": model.info.get("training_steps"),
                     "evaluator": str(ev_path),
                     "evaluator_scores": json.loads(scores_file.read_text()) if scores_file.is_file() else None,
                     "tables": tables, "replications": a.replications, "samples": a.samples, "mm_texts": a.mm_texts,
                     "mm_count": a.mm_count, "machine": f"{platform.machine()}, {a.threads or 'default'} thread(s)",
                     "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%MZ")}
    if a.figure:
        write_figure(res, Path(a.figure))
        if a.results:
            import os

            res["config"]["figure"] = os.path.relpath(a.figure, Path(a.results).parent)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    if a.results:
        path = Path(a.results)
        old = path.read_text(encoding="utf-8") if path.is_file() else ""
        path.write_text(replace_block(old, render(res), BLOCK), encoding="utf-8")
    print(json.dumps(res["summary"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
