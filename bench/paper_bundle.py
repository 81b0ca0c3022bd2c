#!/usr/bin/env python3
"""The paper-size PMG with random weights, as a bundle, for timing it (issue 11; the bench's
`bench/run.sh --paper` builds it when it is missing; docs/performance.md, "The paper-size model").

    models/.venv/bin/python bench/paper_bundle.py                   # target/paper-bundle/d512-fsd4-tgb4-h8-ffn2048
    models/.venv/bin/python bench/paper_bundle.py --out DIR --d-model 64 --layers 1   # a small one (smoke tests)

The generator's sizes are models/configs/paper.toml's [model] section (d_model 512, 4 FSD +
4 TGB layers, 8 heads, FFN 2048), unless a flag overrides one. Everything else is the tiny
bundle's recipe (pmg.tiny_bundle.build_checkpoint): PyTorch's default initialization under a
fixed seed, mean/std of the small synthetic dataset, and the tiny-random text encoder (32-d,
1 layer, no download; the paper's CLIP text tower runs once per request and is not what is
timed). The checkpoint goes through pmg.export.export_bundle like any other, with its int8
variants, so the server runs exactly what it would run for a trained model of this size.
The weights are untrained: the motions are noise, only the timing means anything.

Prints the parameter count, the export time and the bundle's size (stderr), and one JSON line
with the same figures (stdout). With --if-current, a bundle already in --out with the same
model id and sizes is kept as it is.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "models"))  # pmg of this checkout (models/.venv has it installed too)

SIZE_KEYS = ("d_model", "fsd_layers", "tgb_layers", "heads", "ffn")
MIN_FRAMES = 24  # as the default bundle
MAX_FRAMES = 196


def paper_config(**override) -> dict:
    """models/configs/paper.toml as a full config dict, with the tiny bundle's text encoder and
    the given [model] sizes replaced (keys of SIZE_KEYS; None leaves the paper's)."""
    from pmg.config import configs_dir, load_config
    from pmg.tiny_bundle import tiny_config

    cfg = load_config(configs_dir() / "paper.toml").to_dict()
    for k, v in override.items():
        if k not in SIZE_KEYS:
            raise ValueError(f"not a size: {k}")
        if v is not None:
            cfg["model"][k] = int(v)
    m = cfg["model"]
    if m["d_model"] % m["heads"]:
        raise SystemExit(f"paper_bundle: d_model {m['d_model']} is not a multiple of heads {m['heads']}")
    cfg["text"] = tiny_config()["text"]
    cfg["name"] = "paper-random" if tag(m) == tag(_paper_model()) else f"paper-random-{tag(m)}"
    return cfg


def _paper_model() -> dict:
    from pmg.config import configs_dir, load_config

    return load_config(configs_dir() / "paper.toml").to_dict()["model"]


def tag(model: dict) -> str:
    """d512-fsd4-tgb4-h8-ffn2048: the sizes, as a directory name."""
    return (f"d{model['d_model']}-fsd{model['fsd_layers']}-tgb{model['tgb_layers']}-h{model['heads']}"
            f"-ffn{model['ffn']}")


def default_out(model: dict) -> Path:
    return ROOT / "target" / "paper-bundle" / tag(model)


def is_current(out: Path, cfg: dict, int8: bool) -> bool:
    """A bundle in `out` of this config's model id and sizes (with int8 variants if asked)."""
    try:
        man = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    if man.get("model_id") != model_id(cfg):
        return False
    if any(man.get("model", {}).get(k) != cfg["model"][k] for k in SIZE_KEYS):
        return False
    if man.get("text_encoder", {}).get("kind") != cfg["text"]["kind"]:
        return False
    graphs = man.get("graphs", {})
    if not {"prepare", "step"} <= set(graphs):  # exported before the stage graphs
        return False
    has8 = all(graphs.get(g, {}).get("int8") for g in ("fsd", "denoiser"))
    return has8 or not int8


def model_id(cfg: dict) -> str:
    return f"pmg-{cfg['name']}"


def build(out: Path, cfg: dict, int8: bool = True, golden: bool = True, quiet: bool = False) -> dict:
    """Build the checkpoint and export it into `out`; returns the figures."""
    from pmg.export import export_bundle
    from pmg.tiny_bundle import SEED, build_checkpoint

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        ck = build_checkpoint(Path(tmp) / "checkpoint.pt", seed=SEED, config=cfg,
                              command="bench/paper_bundle.py " + " ".join(sys.argv[1:]))
        t1 = time.perf_counter()
        m = cfg["model"]
        man = export_bundle(
            ck, out, int8=int8, model_id=model_id(cfg),
            description=(f"PMG at the paper's generator sizes ({tag(m)}) with random weights and the tiny-random "
                         "text encoder (bench/paper_bundle.py): for timing only, not a usable model."),
            min_frames=MIN_FRAMES, max_frames=MAX_FRAMES, golden=golden, quiet=quiet,
        )
        t2 = time.perf_counter()
    size = sum((out / f).stat().st_size for f in man["files"]) + (out / "manifest.json").stat().st_size
    return {"bundle": str(out), "model_id": man["model_id"], "model": man["model"],
            "text_encoder": man["text_encoder"]["kind"], "parameters": man["model"]["parameters"],
            "int8_graphs": [g for g, s in man["graphs"].items() if s.get("int8")], "golden": golden,
            "checkpoint_s": round(t1 - t0, 1), "export_s": round(t2 - t1, 1), "bundle_bytes": size,
            "built": True}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="bundle directory (default: target/paper-bundle/<sizes>, git-ignored)")
    p.add_argument("--d-model", type=int, help="override paper.toml's d_model (512)")
    p.add_argument("--layers", type=int, help="override both fsd_layers and tgb_layers (4 each)")
    p.add_argument("--fsd-layers", type=int)
    p.add_argument("--tgb-layers", type=int)
    p.add_argument("--heads", type=int, help="override heads (8)")
    p.add_argument("--ffn", type=int, help="override ffn (2048)")
    p.add_argument("--no-int8", action="store_true", help="leave out the int8 variants (made by default)")
    p.add_argument("--no-golden", action="store_true",
                   help="skip the golden fixtures and their check (faster; the server does not need them)")
    p.add_argument("--if-current", action="store_true",
                   help="keep a bundle already in --out with the same model id and sizes")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)

    cfg = paper_config(d_model=a.d_model, fsd_layers=a.fsd_layers if a.fsd_layers is not None else a.layers,
                       tgb_layers=a.tgb_layers if a.tgb_layers is not None else a.layers, heads=a.heads, ffn=a.ffn)
    out = Path(a.out) if a.out else default_out(cfg["model"])
    int8 = not a.no_int8
    if a.if_current and is_current(out, cfg, int8):
        man = json.loads((out / "manifest.json").read_text())
        res = {"bundle": str(out), "model_id": man["model_id"], "model": man["model"],
               "text_encoder": man["text_encoder"]["kind"], "parameters": man["model"]["parameters"],
               "int8_graphs": [g for g, s in man["graphs"].items() if s.get("int8")],
               "golden": (out / "golden").is_dir(), "built": False}
        print(f"paper_bundle: {out}: already there ({res['model_id']}, {res['parameters']:,} parameters)",
              file=sys.stderr)
    else:
        m = cfg["model"]
        print(f"paper_bundle: building {model_id(cfg)} ({tag(m)}, text encoder {cfg['text']['kind']}) into {out}",
              file=sys.stderr)
        res = build(out, cfg, int8=int8, golden=not a.no_golden, quiet=a.quiet)
        print(f"paper_bundle: {res['parameters']:,} parameters (generator, without the text encoder); checkpoint "
              f"{res['checkpoint_s']} s, export {res['export_s']} s (golden fixtures: "
              f"{'yes' if res['golden'] else 'no'}, int8: {', '.join(res['int8_graphs']) or 'none'}); "
              f"{res['bundle_bytes'] / 1e6:.1f} MB", file=sys.stderr)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
