"""The distribution metrics (pmg.quality) on constructed embeddings and joints whose answer
is known, and the text-motion evaluator (pmg.evaluator) trained for a few steps on the
procedural dataset: it learns (loss falls, retrieval beats chance), saves and loads."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pmg import evaluator as E
from pmg import quality as Q
from pmg.data import write_synthetic_dataset


def test_fid_is_zero_on_one_set_and_the_mean_shift_squared_on_a_shifted_one():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((4000, 8))
    assert Q.fid(a, a) == pytest.approx(0.0, abs=1e-9)
    shift = np.array([1.0, -2.0] + [0.0] * 6)
    b = rng.standard_normal((4000, 8)) + shift
    assert Q.fid(a, b) == pytest.approx(5.0, abs=0.15)  # |shift|^2, same covariance
    wide = rng.standard_normal((4000, 8)) * 2.0  # cov 4 I vs I: 8 (1 + 4 - 2 * 2) = 8
    assert Q.fid(a, wide) == pytest.approx(8.0, abs=0.5)
    with pytest.raises(ValueError, match="fid"):
        Q.fid(a, a[:, :4])


def test_r_precision_is_one_for_matched_embeddings_and_chance_for_random_ones():
    rng = np.random.default_rng(1)
    m = rng.standard_normal((640, 16))
    r = Q.retrieval_scores(m, m + 1e-3 * rng.standard_normal(m.shape), rng)
    assert r["r_precision"] == [1.0, 1.0, 1.0] and r["mm_dist"] < 0.01 and r["r_precision_rows"] == 640
    r = Q.retrieval_scores(m, rng.standard_normal(m.shape), rng)
    top1, top2, top3 = r["r_precision"]
    assert abs(top1 - 1 / 32) < 0.025 and abs(top3 - 3 / 32) < 0.04 and top1 <= top2 <= top3
    with pytest.raises(ValueError, match="matched"):
        Q.retrieval_scores(m, m[:10], rng)


def test_diversity_and_multimodality():
    rng = np.random.default_rng(2)
    assert Q.diversity(np.ones((50, 4)), rng) == 0.0
    pts = np.array([[0.0, 0.0], [3.0, 4.0]])
    assert Q.diversity(np.repeat(pts, 200, axis=0), rng) == pytest.approx(2.5, abs=0.6)  # half the pairs 5 apart
    groups = [np.array([[0.0, 0.0], [0.0, 2.0]]), np.array([[1.0, 1.0], [1.0, 3.0]])]
    assert Q.multimodality(groups, rng, pairs=50) == pytest.approx(2.0)  # the only distinct pairs are 2 apart
    with pytest.raises(ValueError):
        Q.multimodality([np.zeros((1, 2))], rng)


def test_ave_measures_the_difference_in_positional_variance():
    rng = np.random.default_rng(3)
    real = rng.standard_normal((60, 22, 3))
    assert Q.ave([real], [real]) == {"ave_root": 0.0, "ave_joints": 0.0}
    still = np.repeat(real[:1], 60, axis=0)  # no motion: its variance is 0
    var = real.var(axis=0)
    got = Q.ave([still], [real])
    assert got["ave_root"] == pytest.approx(np.linalg.norm(var[0]))
    assert got["ave_joints"] == pytest.approx(np.linalg.norm(var, axis=-1).mean())


def test_mean_ci():
    assert Q.mean_ci([1.0, 1.0, 1.0]) == {"mean": 1.0, "ci95": 0.0, "n": 3}
    r = Q.mean_ci([0.0, 2.0])
    assert r["mean"] == 1.0 and r["ci95"] == pytest.approx(1.96 / np.sqrt(2))
    assert Q.mean_ci([]) == {"mean": None, "ci95": None, "n": 0} and Q.mean_ci([5.0])["ci95"] is None


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    write_synthetic_dataset(root, n_clips=60, seed=5, min_frames=48, max_frames=120, test_fraction=0.3)
    return root


def test_the_evaluator_learns_saves_and_loads(synth, tmp_path):
    """A few hundred steps on the procedural dataset's captions (walk, wave, jump, ...): the
    loss falls and test retrieval beats chance by far; the checkpoint reloads to the same
    embeddings."""
    cfg = E.EvaluatorConfig(d_model=32, layers=1, heads=2, ffn=64, embed_dim=16)
    scores = E.train(synth, tmp_path, steps=150, batch=16, lr=1e-3, threads=1, config=cfg, quiet=True)
    log = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert log[-1]["loss"] < 0.7 * log[0]["loss"]
    assert scores["r_precision_rows"] == 0 or scores["r_precision"][0] > 3 / 32
    saved = json.loads((tmp_path / "scores.json").read_text())
    assert saved["steps"] == 150 and saved["fid_real_halves"] >= 0.0

    model = E.load_evaluator(tmp_path / "checkpoint.pt")
    pairs = E.load_pairs(synth, "test")
    emb = model.embed_motions([p.feats for p in pairs])
    assert emb.shape == (len(pairs), 16) and np.allclose(np.linalg.norm(emb, axis=-1), 1.0)
    # padding does not change a motion's embedding: alone or in a batch with a longer one
    short = min(pairs, key=lambda p: len(p.feats)).feats
    long = max(pairs, key=lambda p: len(p.feats)).feats
    alone = model.embed_motions([short])
    both = model.embed_motions([short, long])
    assert np.abs(alone[0] - both[0]).max() < 1e-5
    # retrieval in the learned space: the procedural captions name the motion kind
    text = E.PooledText()
    t = model.embed_texts(text([p.captions[0] for p in pairs]))
    own = (emb * t).sum(-1)
    other = (emb * np.roll(t, 1, axis=0)).sum(-1)
    assert own.mean() > other.mean()


def test_same_caption_pairs_are_not_negatives():
    cfg = E.EvaluatorConfig(d_model=16, layers=1, heads=2, ffn=32, embed_dim=8, text_dim=4)
    model = E.Evaluator(cfg, np.zeros(263, np.float32), np.ones(263, np.float32))
    m = torch.nn.functional.normalize(torch.tensor([[1.0, 0] + [0] * 6, [1.0, 0.01] + [0] * 6]), dim=-1)
    pooled = torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])  # the same caption twice
    # two identical pairs: with masking each row has only its own pair -> loss 0
    assert model.loss(m, m, pooled).item() == pytest.approx(0.0, abs=1e-6)
    different = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    assert model.loss(m, m, different).item() > 0.5  # now they are each other's negatives


def test_canonical_puts_frame_0_at_the_origin_facing_plus_z():
    from pmg.ablations import canonical
    from pmg.data import synth_clip

    joints, _ = synth_clip("walk", 40, np.random.default_rng(0))
    yaw = 1.2
    c, s = np.cos(yaw), np.sin(yaw)
    turned = joints @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]).T + np.array([2.0, 0.0, -1.0])
    out = canonical(turned)
    from pmg import motion as M

    f = M.facing_direction(out[0])
    assert np.allclose(out[0, 0, [0, 2]], 0.0, atol=1e-9) and f[2] > 0.999
    assert np.allclose(out, canonical(joints), atol=1e-6)  # the same motion, wherever it was


def test_the_ablation_run_scores_every_row_and_writes_its_block(synth, tmp_path):
    """pmg-quality end to end on the tiny bundle and an evaluator trained for a few steps:
    every setting of the table and the real row get every metric with a CI, the markdown
    block replaces its old self, and pmg-eval's rewrite of the file keeps it."""
    from pmg import ablations as A
    from pmg.evaluate import keep_blocks, load_model

    cfg = E.EvaluatorConfig(d_model=32, layers=1, heads=2, ffn=64, embed_dim=16)
    E.train(synth, tmp_path / "ev", steps=20, batch=16, threads=1, config=cfg, quiet=True)
    items = A.load_items(synth)
    model = load_model(bundle=str(Path(__file__).resolve().parents[1] / "bundles" / "tiny"), threads=1)
    res = A.run(model, E.load_evaluator(tmp_path / "ev" / "checkpoint.pt"), items, tables=["given"],
                replications=2, samples=12, mm_texts=2, mm_count=2, defaults={"stages": 3, "steps": 3, "guidance": 3.0},
                log=lambda m: None)
    assert set(res["summary"]) == {"real"} | {f"g{g}_k3_s3_w3" for g in (0, 1, 2, 4)}
    for name, row in res["summary"].items():
        assert row["fid"]["n"] == 2 and row["fid"]["ci95"] is not None and row["fid"]["mean"] >= 0
        assert row["ave_root"]["mean"] >= 0 and row["diversity"]["mean"] > 0
        assert (row["multimodality"]["mean"] is None) == (name == "real")
    assert res["summary"]["real"]["ave_root"]["mean"] == 0.0  # the real motions against themselves
    res["config"] = {"command": "pmg-quality ...", "model_id": "tiny", "evaluator": "ev", "evaluator_scores": None,
                     "tables": ["given"], "replications": 2, "samples": 12, "mm_texts": 2, "mm_count": 2,
                     "machine": "test"}
    block = A.render(res)
    assert "| given = 4 |" in block and "| real |" in block and "more given frames lower FID" in block
    doc = A.replace_block("# Results\n\nold text\n", block, A.BLOCK)
    assert doc.count("<!-- keep:quality -->") == 1 and "old text" in doc
    again = A.replace_block(doc, block.replace("given = 4", "given = four"), A.BLOCK)
    assert again.count("<!-- keep:quality -->") == 1 and "given = four" in again and "given = 4 |" not in again
    kept = keep_blocks(again, "# Results (rewritten by pmg-eval)\n")
    assert kept.startswith("# Results (rewritten") and "given = four" in kept
    # --compare: two runs' rows side by side, in a block of its own next to the first
    cmp = A.render_comparison({"tau 0": res, "tau 0.3": res}, "tau", "quality-tau")
    assert cmp.count("| tau 0.3 |") == 4 and cmp.count("| tau 0 |") == 5  # 4 settings each, + the real row
    both = A.replace_block(kept, cmp, "quality-tau")
    assert "given = four" in both and both.count("<!-- keep:quality-tau -->") == 1
