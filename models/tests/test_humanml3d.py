"""scripts/humanml3d.sh on a tiny folder in the official HumanML3D layout, written here:
`train` computes the normalization when missing and trains with DDP over two processes
(torchrun, CPU), `eval` exports, trains the evaluator and writes the quality tables."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np

from pmg.data import write_synthetic_dataset

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "humanml3d.sh"
TINY = ROOT / "models" / "configs" / "tiny.toml"


def _run(*args, env=None):
    e = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)], capture_output=True, text=True, env=e, timeout=900)


def test_train_then_eval_on_a_humanml3d_layout_folder(tmp_path):
    data = tmp_path / "HumanML3D"
    write_synthetic_dataset(data, n_clips=80, seed=2, min_frames=48, max_frames=100, test_fraction=0.45)
    for f in ("pmg_mean.npy", "pmg_std.npy"):  # the official folder has its own Mean/Std, not ours
        (data / f).unlink()
    run = tmp_path / "run"
    r = _run("train", data, run, 2, "--", "--config", TINY, "--steps", 4, "--batch-size", 8, "--quiet", "--threads", 1)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "batch 8 (2 x 4)" in r.stderr, r.stderr[-3000:]  # two DDP processes of 4 rows each
    assert (data / "pmg_mean.npy").is_file() and np.load(data / "pmg_std.npy").shape == (267,)
    assert (run / "checkpoint.pt").is_file() and (run / "state.pt").is_file()
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 4

    out = tmp_path / "eval"
    r = _run("eval", data, run, out, "--", "--tables", "given", "--replications", 2, "--samples", 8,
             "--mm-texts", 1, "--mm-count", 2, "--threads", 1,
             env={"PMG_EVALUATOR_ARGS": "--steps 10 --batch 8 --threads 1"})
    assert r.returncode == 0, r.stderr[-3000:]
    assert (out / "bundle" / "manifest.json").is_file() and (out / "evaluator" / "checkpoint.pt").is_file()
    res = json.loads((out / "quality.json").read_text())
    assert set(res["summary"]) == {"real", "g0_k3_s10_w3", "g1_k3_s10_w3", "g2_k3_s10_w3", "g4_k3_s10_w3"}
    assert "| given = 4 |" in (out / "results.md").read_text() and (out / "results-quality.png").is_file()


def test_the_script_refuses_a_folder_that_is_not_humanml3d(tmp_path):
    r = _run("train", tmp_path, tmp_path / "run")
    assert r.returncode == 2 and "new_joint_vecs missing" in r.stderr
    r = _run("bogus")
    assert r.returncode == 2 and "humanml3d.sh train DATA RUN" in r.stderr
