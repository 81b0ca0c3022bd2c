"""pmg-eval's Done-when figures over several placements of the given frames, in one
command. On motion the model never saw one placement says little: on HumanML3D's clip
012314 the joint error at 2 given frames ranges from 48 to 167 cm over 20 seeds, and the
difference from lerp's from 0.6 cm below it to 5.8 above.

    python models/scripts/unseen_eval.py --bundle models/bundles/default \
        --data /tmp/cmu/folder --seeds 4 [--json OUT.json] [--threads 2]

DIR comes from models/scripts/cmu_clip_folder.py or golden_clip_folder.py (or any
folder in the pmg.data layout with a test split). Seed S runs

    pmg-eval --bundle B --data DIR --split test --clips 64 --seed S --control-seeds 1
        --travel-seeds 1 --travel-prompts 1 --no-figure

so each seed places the given frames anew and draws new noise. The table gives each
criterion's values per seed and their mean over the seeds; "mean holds" applies the
criterion's rule to the means (a joint error against lerp's, a speed against twice the
real takes'), "every seed" says whether it held on each seed on its own. The keyframe
row takes the largest error of all seeds; the travel and text-control rows hold when
they hold on every seed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pmg import evaluate  # noqa: E402


def _rule(criterion: str, values: dict, ks: list[str]) -> bool | None:
    """The criterion's rule applied to (mean) values; None for the rows that only hold
    seed by seed (travel, text control)."""
    if "lerp" in values:
        return all(values[k] <= values["lerp"] for k in ks)
    if "2x the real" in criterion:
        return all(values[k] <= 2 * values["real"] for k in ks)
    if criterion.startswith("bone-length variation"):
        return all(values[k] <= 100 * evaluate.BONE_VARIATION_LIMIT for k in ks)
    if "max_m" in values:
        return values["max_m"] <= evaluate.KEYFRAME_LIMIT
    return None


def aggregate(runs: list[dict]) -> list[dict]:
    """One row per Done-when criterion of pmg-eval dicts ``runs`` (one per seed, same
    settings): per-seed values and holds, the mean values, and the rule on the means."""
    rows = []
    for i, first in enumerate(runs[0]["done_when"]):
        per = [r["done_when"][i] for r in runs]
        if any(p["criterion"] != first["criterion"] for p in per):
            raise ValueError(f"the runs' Done-when rows differ at {i}: {[p['criterion'] for p in per]}")
        row = {"criterion": first["criterion"], "per_seed": [p.get("values") for p in per],
               "holds_per_seed": [p["holds"] for p in per]}
        vals = [p.get("values") or {} for p in per]
        num = [k for k, v in vals[0].items() if isinstance(v, (int, float)) and all(
            isinstance(x.get(k), (int, float)) for x in vals)]
        if "max_m" in num:
            row["over_seeds"] = {"max_m": max(x["max_m"] for x in vals)}
        elif num:
            row["over_seeds"] = {k: sum(x[k] for x in vals) / len(vals) for k in num}
        ks = [k for k in row.get("over_seeds", {}) if k.startswith("pmg_")]
        row["mean_holds"] = _rule(first["criterion"], row.get("over_seeds", {}), ks) if num else None
        row["every_seed"] = all(h is True for h in row["holds_per_seed"])
        rows.append(row)
    return rows


def _fmt(values: dict | None) -> str:
    if not values:
        return "-"
    return ", ".join(f"{k} {v:.4g}" for k, v in values.items() if isinstance(v, (int, float)))


def render(rows: list[dict], seeds: list[int]) -> str:
    lines = [f"| criterion | {' | '.join(f'seed {s}' for s in seeds)} | over the seeds | mean holds | every seed |",
             "|---" * (len(seeds) + 4) + "|"]
    for r in rows:
        cells = [f"{_fmt(v)} ({'holds' if h else 'fails' if h is False else 'not run'})"
                 for v, h in zip(r["per_seed"], r["holds_per_seed"])]
        mean = "-" if r["mean_holds"] is None else ("yes" if r["mean_holds"] else "no")
        lines.append(f"| {r['criterion']} | {' | '.join(cells)} | {_fmt(r.get('over_seeds'))} | {mean} | "
                     f"{'yes' if r['every_seed'] else 'no'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="unseen_eval.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--data", required=True, help="evaluation folder (pmg.data layout, a test split)")
    p.add_argument("--seeds", type=int, default=4, help="seeds 0..N-1 (default 4)")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", help="write the per-seed pmg-eval dicts and the table's rows here")
    p.add_argument("extra", nargs="*", help="more pmg-eval arguments, after --")
    a = p.parse_args(argv)
    if a.seeds < 1:
        p.error("--seeds: at least 1")
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for s in seeds:
            out = Path(tmp) / f"seed{s}.json"
            # each run's own summary goes to stderr: stdout is the table
            with contextlib.redirect_stdout(sys.stderr):
                rc = evaluate.main(["--bundle", a.bundle, "--data", a.data, "--split", "test", "--clips", "64",
                                    "--seed", str(s), "--control-seeds", "1", "--travel-seeds", "1",
                                    "--travel-prompts", "1", "--no-figure", "--threads", str(a.threads), "--quiet",
                                    "--json", str(out), *a.extra])
            if rc:
                return rc
            runs.append(json.loads(out.read_text()))
    rows = aggregate(runs)
    print(render(rows, seeds))
    if a.json:
        Path(a.json).write_text(json.dumps({"seeds": seeds, "rows": rows, "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
