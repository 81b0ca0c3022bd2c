"""Builds models/bundles/default from the default model's training run.

    models/.venv/bin/python models/scripts/build_default_bundle.py \
        --checkpoint models/runs/bandai/checkpoint.pt --data models/data/bandai \
        --out models/bundles/default

1. `pmg.export.export_bundle` with int8 variants (ONNX Runtime vs PyTorch parity is
   checked there), without golden/ (the cross-language fixtures live in the tiny bundle),
   and the default guidance scale ``GUIDANCE``.
2. The text encoder ships in a compact form only, to keep the repository small (fp32
   MiniLM is 90 MB): int8 (dynamic quantization) when its token features keep a cosine
   of at least 0.99 to fp32 on every token of every caption of the training data, else
   fp32 arithmetic on weights stored as fp16 (a Cast per weight, folded by ONNX Runtime
   at load). The figures of both go into the manifest.
3. The training log and config are copied in, the manifest is rewritten (hashes) and
   the bundle is loaded back with `pmg.bundle.load_bundle`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import helper, numpy_helper

from pmg.bundle import load_bundle, write_manifest
from pmg.data import read_captions
from pmg.export import export_bundle
from tokenizers import Tokenizer

#: The default model's guidance scale: 2.0, not the paper's 3.0. Measured with pmg-eval (K = 3,
#: joint error at 2 / 4 given frames, docs/default-model.md "Guidance scale"): the Bandai
#: test takes 15.07 / 7.87 cm at 3.0, 13.0 / 6.6 at 2.0; the CMU windows it never saw
#: (unseen_eval.py, 4 seeds) 38.15 / 22.71 -> 38.54 / 21.63 (lerp 40.44 / 25.54); text
#: control and travel hold at both.
GUIDANCE = 2.0

DATA = {
    "name": "Bandai Namco Research Motion Dataset (datasets 1 and 2), imported with pmg-import-bvh",
    "license": "CC BY-NC 4.0 (non-commercial use only)",
    "attribution": "Bandai Namco Research Inc., Bandai-Namco-Research-Motiondataset "
                   "(https://github.com/BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset)",
}


def captions(data: Path) -> list[str]:
    out = set()
    for f in sorted((data / "texts").glob("*.txt")):
        out.update(c.text for c in read_captions(f))
    return sorted(out)


def fp16_weights(src: Path, dst: Path) -> None:
    """Store every large float weight of `src` as fp16 with a Cast back to float32, so
    the file halves and the arithmetic stays fp32."""
    model = onnx.load(str(src))
    g = model.graph
    keep, casts = [], []
    for init in g.initializer:
        arr = numpy_helper.to_array(init)
        if arr.dtype == np.float32 and arr.size >= 1024:
            half = numpy_helper.from_array(arr.astype(np.float16), init.name + "_fp16")
            keep.append(half)
            casts.append(helper.make_node("Cast", [half.name], [init.name], to=onnx.TensorProto.FLOAT,
                                          name=init.name + "_cast"))
        else:
            keep.append(init)
    del g.initializer[:]
    g.initializer.extend(keep)
    nodes = casts + list(g.node)
    del g.node[:]
    g.node.extend(nodes)
    onnx.checker.check_model(model)
    onnx.save(model, str(dst))


def token_cosine(bundle_dir: Path, candidate: Path, texts: list[str]) -> dict:
    """Per-token cosine of `candidate`'s token features vs the fp32 text encoder's over
    every caption (each tokenized alone, so every token is valid)."""
    m = json.loads((bundle_dir / "manifest.json").read_text())
    tok = Tokenizer.from_file(str(bundle_dir / m["text_encoder"]["tokenizer"]))
    g = m["graphs"]["text_encoder"]
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    fp32 = ort.InferenceSession(str(bundle_dir / g["file"]), so, providers=["CPUExecutionProvider"])
    int8 = ort.InferenceSession(str(candidate), so, providers=["CPUExecutionProvider"])
    cos = []
    for text in texts:
        ids = np.asarray([tok.encode(text).ids], dtype=np.int64)
        feeds = {"input_ids": ids, "attention_mask": np.ones_like(ids)}
        a = fp32.run(None, feeds)[0][0]
        b = int8.run(None, feeds)[0][0]
        cos.append((a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-12))
    c = np.concatenate(cos)
    return {"captions": len(texts), "tokens": int(c.size), "min_cosine": float(c.min()),
            "mean_cosine": float(c.mean()), "p01_cosine": float(np.quantile(c, 0.01))}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="the imported dataset (for the captions)")
    p.add_argument("--out", required=True)
    p.add_argument("--min-frames", type=int, default=24)
    a = p.parse_args(argv)
    ckpt, data, out = Path(a.checkpoint), Path(a.data), Path(a.out)
    run = ckpt.parent
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp) / "bundle"
        export_bundle(ckpt, tmp, int8=True, model_id="pmg-bandai-small", golden=False,
                      min_frames=a.min_frames, data_info=DATA, guidance=GUIDANCE,
                      description="PMG (small, CPU-trained) on the Bandai Namco mocap; "
                                  "text encoder all-MiniLM-L6-v2 (compact form: see graphs.text_encoder)")
        texts = captions(data)
        m = json.loads((tmp / "manifest.json").read_text())
        g = m["graphs"]["text_encoder"]
        int8_path = tmp / g.pop("int8")
        checks = {"int8": token_cosine(tmp, int8_path, texts)}
        if checks["int8"]["min_cosine"] >= 0.99:
            chosen, path = "int8 dynamic (onnxruntime.quantization)", int8_path
        else:
            path = tmp / "text_encoder.fp16w.onnx"
            fp16_weights(tmp / g["file"], path)
            checks["fp16_weights"] = token_cosine(tmp, path, texts)
            if checks["fp16_weights"]["min_cosine"] < 0.99:
                raise SystemExit(f"no compact text encoder keeps cosine 0.99: {checks}")
            chosen = "fp16-stored weights, fp32 arithmetic"
            int8_path.unlink()
        (tmp / g["file"]).unlink()
        path.rename(tmp / g["file"])
        g["compact"] = {"chosen": chosen, "token_cosine_vs_fp32_on_captions": checks}
        m["text_encoder"]["compact"] = chosen
        check = checks
        for name in ("training_log.jsonl", "config.json"):
            if (run / ("log.jsonl" if name == "training_log.jsonl" else name)).exists():
                shutil.copy(run / ("log.jsonl" if name == "training_log.jsonl" else name), tmp / name)
        m.setdefault("training", {})["log"] = "training_log.jsonl"
        m["training"]["reproduce"] = (
            "models/.venv/bin/pmg-train --config models/configs/bandai.toml --data models/data/bandai "
            "--out models/runs/bandai --threads 1")
        write_manifest(tmp, m)
        load_bundle(tmp)
        if out.exists():
            shutil.rmtree(out)
        shutil.copytree(tmp, out)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(json.dumps({"bundle": str(out), "bytes": size, "text_encoder": check}, indent=2))


if __name__ == "__main__":
    main()
