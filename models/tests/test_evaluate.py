"""pmg-eval: each metric on constructed motions, the run's wiring with a stub model, and the
script end to end on a tiny synthetic dataset with the tiny bundle and a tiny checkpoint."""

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from pmg import evaluate as E
from pmg import motion as M
from pmg.bundle import load_bundle
from pmg.data import synth_clip, write_synthetic_dataset
from script_support import load_script

TINY = Path(__file__).resolve().parents[1] / "bundles" / "tiny"


def _pose(seed=0):
    """A plausible standing pose [22, 3]: the synthetic data's stand clip, frame 0."""
    j, _ = synth_clip("stand", 10, np.random.default_rng(seed))
    return j[0].astype(np.float64)


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------


def test_mpjpe_of_a_known_offset():
    rng = np.random.default_rng(1)
    real = rng.normal(size=(30, 22, 3))
    pred = real + np.array([0.03, 0.04, 0.0])  # 5 cm everywhere
    assert E.mpjpe(pred, real) == pytest.approx(0.05, abs=1e-12)
    pred2 = real.copy()
    pred2[[3, 7]] += np.array([0.0, 0.0, 0.2])
    assert E.mpjpe(pred2, real, frames=[3, 7]) == pytest.approx(0.2)
    assert E.mpjpe(pred2, real, frames=[0, 1, 2, 3]) == pytest.approx(0.05)
    assert E.mpjpe(pred2, real) == pytest.approx(0.4 / 30)
    # root-relative: a translated motion has the same pose
    moved = real + np.array([1.0, 0.5, -2.0]) * np.arange(30)[:, None, None]
    assert E.mpjpe(E.root_relative(moved), E.root_relative(real)) == pytest.approx(0.0, abs=1e-12)
    assert E.mpjpe(moved, real) > 1.0
    with pytest.raises(ValueError):
        E.mpjpe(pred, real[:-1])
    with pytest.raises(ValueError):
        E.mpjpe(pred, real, frames=[])


def test_keyframe_error_max_and_mean():
    j = np.zeros((10, 22, 3))
    target = np.zeros((22, 3))
    target[5] = [0.0, 0.1, 0.0]
    mx, mean = E.keyframe_error(j, [(2, target), (6, np.zeros((22, 3)))])
    assert mx == pytest.approx(0.1)
    assert mean == pytest.approx(0.1 / 44)


def test_hold_and_lerp_baselines():
    a, b = np.zeros((22, 3)), np.ones((22, 3))
    hold = E.hold_baseline(7, [5, 1], np.stack([b, a]))  # unsorted input
    assert hold.shape == (7, 22, 3)
    # frames 0..3 nearest to 1 (3 is a tie: the earlier), 4..6 nearest to 5
    assert [float(hold[t, 0, 0]) for t in range(7)] == [0, 0, 0, 0, 1, 1, 1]
    lerp = E.lerp_baseline(7, [1, 5], np.stack([a, b]))
    assert [float(lerp[t, 3, 2]) for t in range(7)] == pytest.approx([0, 0, 0.25, 0.5, 0.75, 1, 1])
    one = E.lerp_baseline(4, [2], b[None])
    assert np.all(one == 1) and np.all(E.hold_baseline(4, [2], b[None]) == 1)
    with pytest.raises(ValueError):
        E.hold_baseline(4, [4], b[None])
    with pytest.raises(ValueError):
        E.lerp_baseline(4, [1, 1], np.stack([a, b]))


def test_transition_jump():
    j = np.zeros((6, 22, 3))
    j[2] += [0.0, 0.3, 0.0]  # the given frame pops 30 cm out of a still motion
    v, n = E.transition_jump(j, [2])
    assert (v, n) == (pytest.approx(0.3), 2)
    v, n = E.transition_jump(j, [0, 1])  # neighbours: only frame 2 (0's other side is out, 1 is given)
    assert n == 1 and v == pytest.approx(0.3)


def _feet(n, y_left, y_right, vx_left, vx_right, fps=20):
    j = np.zeros((n, 22, 3))
    t = np.arange(n) / fps
    j[:, 10, 1], j[:, 11, 1] = y_left, y_right
    j[:, 10, 0], j[:, 11, 0] = vx_left * t, vx_right * t
    j[:, 11, 2] = 0.2
    return j


def test_foot_skating_of_a_sliding_foot():
    # both feet on the floor, sliding at 1 m/s (5 cm a frame at 20 fps)
    s = E.foot_skating(_feet(21, 0.0, 0.0, 1.0, 1.0))
    assert s["skate_speed"] == pytest.approx(1.0)
    assert s["skate_ratio"] == 1.0 and s["near_floor"] == 1.0 and s["frame_pairs"] == 20
    # planted feet: no skating
    s = E.foot_skating(_feet(21, 0.0, 0.01, 0.0, 0.0))
    assert s["skate_speed"] == 0.0 and s["skate_ratio"] == 0.0
    # a foot in the air moving fast does not count; the planted one gives the speed 0
    s = E.foot_skating(_feet(21, 0.0, 0.3, 0.0, 3.0))
    assert s["skate_speed"] == 0.0 and s["skate_ratio"] == 0.0 and s["near_floor"] == 0.5
    # weighting: a foot at half the height threshold weighs 2 - sqrt(2)
    w = 2 - np.sqrt(2)
    s = E.foot_skating(_feet(21, 0.0, E.SKATE_HEIGHT / 2, 0.0, 1.0))
    assert s["skate_speed"] == pytest.approx(w * 1.0 / (1 + w))
    assert s["skate_ratio"] == 1.0  # below 5 cm and 5 cm a frame > 2.5 cm
    # slow slide (1 cm a frame) is counted in the speed but not in the ratio
    s = E.foot_skating(_feet(21, 0.0, 0.0, 0.2, 0.2))
    assert s["skate_speed"] == pytest.approx(0.2) and s["skate_ratio"] == 0.0
    # nothing near the floor: speed undefined
    assert np.isnan(E.foot_skating(_feet(5, 0.5, 0.5, 1.0, 1.0))["skate_speed"])


def test_foot_skating_pools_motions_exactly():
    a = _feet(11, 0.0, 0.0, 1.0, 1.0)  # 10 pairs at 1 m/s
    b = _feet(31, 0.0, 0.0, 0.0, 0.0)  # 30 pairs at 0
    s = E.foot_skating([a, b])
    assert s["skate_speed"] == pytest.approx(10 / 40)
    assert s["skate_ratio"] == pytest.approx(10 / 40)
    assert s["frame_pairs"] == 40


def test_root_travel_and_wrist_lift():
    pose = _pose()
    n = 40
    walk = np.repeat(pose[None], n, axis=0)
    walk[..., 2] += np.linspace(0, 2.0, n)[:, None]  # 2 m forward
    walk[..., 0] += np.linspace(0, 1.5, n)[:, None]  # and 1.5 m sideways
    assert E.root_travel(walk) == pytest.approx(2.5)
    still = np.repeat(pose[None], n, axis=0)
    assert E.root_travel(still) == pytest.approx(0.0)

    raise_l = still.copy()
    up = np.sin(np.linspace(0, np.pi, n))  # up and down again, peak mid-clip
    raise_l[:, 20, 1] += 0.8 * up
    raise_l[:, 21, 1] += 0.1 * np.cos(np.linspace(0, np.pi, n))  # the other wrist moves a little
    v, t = E.wrist_lift(raise_l)
    assert t == int(np.argmax(raise_l[:, 20, 1]))
    assert v == pytest.approx(raise_l[t, 20, 1] - raise_l[t, 21, 1]) and v > 0.5
    # the mirrored motion raises the right hand: the same size, the other sign
    vm, tm = E.wrist_lift(M.mirror_joints(raise_l))
    assert tm == t and vm == pytest.approx(-v, abs=1e-6)


def test_given_frames_seeded_distinct_sorted():
    a = E.given_frames(50, 4, seed=0, clip_index=3)
    assert a == E.given_frames(50, 4, seed=0, clip_index=3)
    assert a == sorted(set(a)) and len(a) == 4 and all(0 <= f < 50 for f in a)
    assert a != E.given_frames(50, 4, seed=1, clip_index=3)


def test_given_frames_spread_evenly():
    assert E.given_frames(100, 2, 0, 0, "ends") == [0, 99]
    assert E.given_frames(100, 4, 0, 0, "ends") == [0, 33, 66, 99]
    assert E.given_frames(100, 1, 0, 0, "ends") == [0]
    assert E.given_frames(100, 4, 0, 0, "centred") == [12, 37, 62, 87]
    assert E.given_frames(100, 1, 0, 0, "centred") == [50]
    # the same for every seed and clip: the placement is the clip's, not the draw's
    assert E.given_frames(100, 4, 5, 7, "centred") == E.given_frames(100, 4, 0, 0, "centred")
    with pytest.raises(ValueError, match="placement 'middle'"):
        E.given_frames(100, 2, 0, 0, "middle")


# --------------------------------------------------------------------------------------------
# the run, with a stub model: its wiring against the metric functions
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    write_synthetic_dataset(root, n_clips=20, seed=0, min_frames=40, max_frames=56)
    return root


class LerpModel(E.EvalModel):
    """'Generates' the lerp baseline of the keyframes; with none (text-only), a standing pose
    carried along +Z at 1 m/s from the origin."""

    def __init__(self):
        super().__init__("stub", "-", "stub-lerp", None, np.zeros(267, np.float32), np.ones(267, np.float32),
                         np.array(M.DEFAULT_CONTACT_HEIGHT, np.float32), 16, 196,
                         {"stages": 3, "steps": 10, "guidance": 3.0}, {"source": "stub", "path": "-",
                                                                      "model_id": "stub-lerp"})
        self.calls = []

    def generate(self, text, n_frames, keyframes, stages, steps, guidance, seed):
        self.calls.append((text, n_frames, [f for f, _ in keyframes], stages, steps, guidance, seed))
        if not keyframes:
            pose = _pose() - _pose()[0] * np.array([1.0, 0.0, 1.0])
            j = np.repeat(pose[None], n_frames, axis=0)
            j[..., 2] += (np.arange(n_frames) / E.FPS)[:, None]
            return j.astype(np.float32)
        f = [int(a) for a, _ in keyframes]
        return E.lerp_baseline(n_frames, f, np.stack([p for _, p in keyframes]))


def test_evaluate_wiring_with_a_stub_model(synth):
    m = LerpModel()
    ev = E.evaluate(m, synth, n_clips=2, seed=0, stages=(1, 3), control_seeds=2, control_frames=48,
                    travel_seeds=2, travel_frames=41, travel_prompts=2)
    assert ev["format"] == E.FORMAT and ev["data"]["clips"] == 2
    assert ev["settings"]["given_counts"] == [1, 2, 4, 8]
    for g in (1, 2, 4, 8):
        r = ev["mpjpe_m"][f"given_{g}"]
        assert r["pmg_k1"] == r["pmg_k3"] == r["lerp"]  # the model is the lerp baseline
        rl = ev["mpjpe_root_relative_m"][f"given_{g}"]
        assert rl["pmg_k1"] == rl["lerp"] and rl["frames"] == r["frames"]
        assert r["hold"] is not None and r["frames"] > 0
    for k in (1, 3):
        assert ev["keyframe_error_m"][f"pmg_k{k}"]["max"] == 0.0
    # the foot-skating of the generated motions is that of the lerp motions, recomputed here
    clips, _ = E.load_clips(synth, "test", 2, 16, 196, 0)
    lerps = []
    for ci, c in enumerate(clips):
        for g in (1, 2, 4, 8):
            f = E.given_frames(len(c.joints), g, 0, ci)
            lerps.append(E.lerp_baseline(len(c.joints), f, c.joints[f]))
    want = E.foot_skating(lerps)
    got = ev["foot_skating"]["pmg_k1"]
    assert got["frame_pairs"] == want["frame_pairs"]
    assert got["skate_ratio"] == pytest.approx(want["skate_ratio"], abs=1e-4)
    real = E.foot_skating([c.joints for c in clips])
    assert ev["foot_skating"]["real"]["skate_ratio"] == pytest.approx(real["skate_ratio"], abs=1e-4)
    # text control: a held pose travels nowhere, for either prompt -> the claim does not hold
    tc = ev["text_control"]
    assert tc["walk_vs_wave"]["walk_mean"] == 0.0 and tc["walk_vs_wave"]["holds"] is False
    assert tc["raise_left"]["left_mean"] == tc["raise_left"]["right_mean"]
    # generation calls: 2 clips x 4 given counts x 2 K, then 2 seeds x 4 prompts, then 2 walk prompts x 2
    # seeds (text-only); K=1 and K=3 share seeds
    assert len(m.calls) == 2 * 4 * 2 + 2 * 4 + 2 * 2
    run = m.calls[:16]
    assert [c[3] for c in run[:2]] == [1, 3] and run[0][6] == run[1][6] and run[0][2] == run[1][2]
    ctrl = m.calls[16:24]
    assert {c[0] for c in ctrl} == set(E.CONTROL_PROMPTS.values())
    assert all(c[1] == 48 and c[2] == [0] and c[3] == 3 for c in ctrl)
    assert len({c[6] for c in ctrl[:4]}) == 1  # the prompts of one seed share the noise seed
    # motion quality: the model is lerp, so its rows are lerp's; real takes recomputed here
    q = ev["quality"]
    for g in (1, 2, 4, 8):
        r = q["rows"][f"given_{g}"]
        for f in ("root_accel_mps2", "joint_accel_mps2", "bone_variation_pct", "lowest_foot_m", "foot_lift_m",
                  "foot_flips_pct"):
            assert r["pmg_k1"][f] == r["pmg_k3"][f] == r["lerp"][f]
        assert r["pmg_k1"]["keyframe_error_max_m"] == 0.0 and r["hold"]["keyframe_error_max_m"] == 0.0
        assert r["pmg_k1"]["mpjpe_m"] == ev["mpjpe_m"][f"given_{g}"]["pmg_k1"]
    assert r["lerp"]["motions"] == 2
    assert q["all_given"]["lerp"]["motions"] == 8
    reals = [c.joints for c in clips]
    assert q["real"]["root_accel_mps2"] == pytest.approx(E.root_acceleration(reals), abs=1e-4)
    assert q["real"]["bone_variation_pct"] == pytest.approx(100 * E.bone_variation(reals), abs=1e-4)
    assert q["real"]["lowest_foot_m"] == pytest.approx(E.mean_lowest_foot(reals), abs=1e-4)
    assert q["real"]["foot_lift_m"] == pytest.approx(E.foot_lift(reals), abs=1e-4)
    assert q["real"]["foot_flips_pct"] == pytest.approx(E.foot_flips(reals), abs=1e-4)
    # with one given frame lerp holds the pose: no acceleration
    assert q["rows"]["given_1"]["lerp"]["root_accel_mps2"] == 0.0
    # text-only travel: the stub walks 1 m/s along +Z, so 40 frames -> 2 m, path 2 m
    tt = ev["text_travel"]
    assert tt["prompts"][0] == E.WALK_PROMPT and len(tt["prompts"]) == 2
    assert tt["prompts"][1].startswith("a person walks")
    w = tt["runs"][E.WALK_PROMPT]
    assert w["travel_m"] == [2.0, 2.0] and w["path_mean_m"] == pytest.approx(2.0)
    assert w["root_accel_mps2"] == pytest.approx(0.0, abs=1e-3)
    travel_calls = m.calls[24:]
    assert all(c[1] == 41 and c[2] == [] and c[3] == 3 for c in travel_calls)
    # done when: computed from the figures
    dw = {c["criterion"]: c for c in ev["done_when"]}
    assert len(dw) == 8
    kf = next(c for c in ev["done_when"] if c["criterion"].startswith("keyframes met"))
    assert kf["holds"] is True
    tr = next(c for c in ev["done_when"] if "travels" in c["criterion"])
    assert tr["holds"] is False and tr["values"]["seeds_in_range"] == 0  # 2 m < 3 m
    mj = next(c for c in ev["done_when"] if "2 given frames" in c["criterion"])
    assert mj["holds"] is True  # the model is lerp: equal counts as <=
    tc = next(c for c in ev["done_when"] if c["criterion"].startswith("text control"))
    assert tc["holds"] is False  # a held pose raises no hand and walks nowhere
    assert ev["figure"] is None  # no figure asked for
    json.dumps(ev, allow_nan=False)
    page = E.render_results(ev)
    for h in ("## Done when (issue 9)", "## 1. Keyframe error", "## 2.", "## 3. Foot skating", "## 4. Text control",
              "## 5. Motion quality", "## 6. Text-only travel", "## Reproduce"):
        assert h in page
    assert page.index("## Done when") < page.index("## 1. Keyframe error")
    assert "## 7. Picture" not in page
    assert "| 8 | PMG K=3 |" in page and "| - | **real takes** |" in page


# --------------------------------------------------------------------------------------------
# end to end: the script on the tiny bundle and on a tiny checkpoint
# --------------------------------------------------------------------------------------------


def test_script_end_to_end_on_the_tiny_bundle(synth, tmp_path, capsys):
    bundle = tmp_path / "tiny"
    shutil.copytree(TINY, bundle)
    results, js = tmp_path / "results.md", tmp_path / "ev.json"
    rc = E.main(["--bundle", str(bundle), "--data", str(synth), "--clips", "2", "--control-seeds", "1",
                 "--control-frames", "40", "--steps", "3", "--threads", "1", "--travel-seeds", "2",
                 "--travel-frames", "40", "--travel-prompts", "2", "--figure-clips", "2", "--write-manifest",
                 "--results", str(results), "--json", str(js), "--quiet"])
    assert rc == 0
    assert "pmg-eval: pmg-tiny-random" in capsys.readouterr().out
    ev = json.loads(js.read_text())
    b = load_bundle(bundle)  # the rewritten manifest is valid and its hashes still match
    assert b.manifest["evaluation"] == ev
    assert set(ev) >= {"format", "date", "command", "model", "data", "settings", "keyframe_error_m", "mpjpe_m",
                       "mpjpe_root_relative_m", "transition_m", "foot_skating", "text_control", "runtime",
                       "quality", "text_travel", "figure", "done_when"}
    assert ev["model"]["model_id"] == "pmg-tiny-random" and ev["model"]["source"] == "bundle"
    assert ev["settings"]["steps"] == 3 and ev["settings"]["stages"] == [1, 3]
    assert ev["command"].startswith("pmg-eval --bundle")
    assert set(ev["mpjpe_m"]) == {"given_1", "given_2", "given_4", "given_8"}
    for r in ev["mpjpe_m"].values():
        assert set(r) == {"frames", "hold", "lerp", "pmg_k1", "pmg_k3"}
        assert all(v >= 0 for k, v in r.items())
    for k in ("pmg_k1", "pmg_k3"):
        assert ev["keyframe_error_m"][k]["max"] < 1e-4  # the given poses come back (float32 round-off)
    assert set(ev["foot_skating"]) == {"real", "pmg_k1", "pmg_k3"}
    assert ev["text_control"]["keyframe_error"]["max"] < 1e-4
    assert isinstance(ev["text_control"]["walk_vs_wave"]["holds"], bool)
    q = ev["quality"]
    assert set(q["rows"]) == {"given_1", "given_2", "given_4", "given_8"}
    for row in q["rows"].values():
        assert set(row) == {"hold", "lerp", "pmg_k1", "pmg_k3"}
        for k in ("pmg_k1", "pmg_k3"):
            r = row[k]
            assert r["keyframe_error_max_m"] < 1e-4 and r["root_accel_mps2"] >= 0 and r["bone_variation_pct"] >= 0
    assert q["real"]["motions"] == 2
    tt = ev["text_travel"]
    assert tt["frames"] == 40 and tt["seeds"] == 2 and tt["prompts"][0] == E.WALK_PROMPT
    assert all(len(r["travel_m"]) == 2 and len(r["path_m"]) == 2 for r in tt["runs"].values())
    assert all(r["path_m"][i] >= r["travel_m"][i] - 1e-3 for r in tt["runs"].values() for i in range(2))
    assert [type(c["holds"]) for c in ev["done_when"]] == [bool] * 8
    # the picture, next to the results page by default
    png = tmp_path / "results-motion.png"
    assert ev["figure"]["path"] == str(png) and len(ev["figure"]["clips"]) == 2
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    page = results.read_text()
    assert "pmg-tiny-random" in page and ev["command"] in page and ev["date"] in page
    for h in ("## Done when (issue 9)", "## 5. Motion quality", "## 6. Text-only travel", "## 7. Picture",
              "](results-motion.png)", "| all | PMG K=1 |", "| - | **real takes** |",
              f"| \"{E.WALK_PROMPT}\" |", "root acc.", "bone var. (%)", "lowest foot (m)", "foot lift (m)"):
        assert h in page, h
    # the committed bundle is untouched
    assert "evaluation" not in json.loads((TINY / "manifest.json").read_text())


def test_script_on_a_checkpoint(synth, tmp_path):
    from pmg.tiny_bundle import build_checkpoint

    ck = build_checkpoint(tmp_path / "checkpoint.pt")
    js = tmp_path / "ev.json"
    rc = E.main(["--checkpoint", str(ck), "--data", str(synth), "--clips", "1", "--stages", "2",
                 "--steps", "2", "--control-seeds", "1", "--control-frames", "40", "--travel-seeds", "1",
                 "--travel-prompts", "1", "--travel-frames", "40", "--json", str(js), "--quiet"])
    assert rc == 0
    ev = json.loads(js.read_text())
    assert ev["model"]["source"] == "checkpoint" and ev["model"]["training_steps"] == 0
    assert ev["settings"]["stages"] == [2] and set(ev["mpjpe_m"]["given_1"]) == {"frames", "hold", "lerp", "pmg_k2"}
    assert ev["figure"] is None and set(ev["quality"]["all_given"]) == {"hold", "lerp", "pmg_k2"}
    assert ev["keyframe_error_m"]["pmg_k2"]["max"] < 1e-4


def test_script_rejects_bad_options(tmp_path):
    with pytest.raises(SystemExit):
        E.main(["--checkpoint", "x.pt", "--write-manifest"])
    with pytest.raises(SystemExit):
        E.main(["--bundle", str(TINY), "--checkpoint", "x.pt"])
    with pytest.raises(SystemExit):
        E.main(["--bundle", str(TINY), "--stages", "0"])


def test_replay_eval_gives_the_recorded_figures_and_measures_a_variant(synth, tmp_path):
    """scripts/replay_eval.py: a replay of the stored samples reproduces the recorded run's
    figures; a variant of the output stages (no foot lock) changes the slide and keeps the
    keyframes; a replay with other arguments is refused, naming the call."""
    import pmg.footlock
    import pmg.sampler

    R = load_script("replay_eval")
    real = (pmg.sampler.sample_with, pmg.sampler.output, pmg.footlock.lock_feet)
    store = tmp_path / "samples.pkl"
    args = ["--bundle", str(TINY), "--data", str(synth), "--clips", "2", "--control-seeds", "1", "--control-frames",
            "40", "--steps", "3", "--threads", "1", "--travel-seeds", "1", "--travel-frames", "40",
            "--travel-prompts", "1", "--no-figure", "--quiet"]
    R.main(["record", str(store), "--", *args, "--json", str(tmp_path / "rec.json")])
    R.main(["replay", str(store), "--", *args, "--json", str(tmp_path / "rep.json")])
    variant = tmp_path / "nolock.py"
    variant.write_text("import pmg.footlock as L\nL.lock_feet = lambda p, contact, given, lengths: p\n")
    R.main(["replay", str(store), "--variant", str(variant), "--", *args, "--json", str(tmp_path / "var.json")])
    pmg.footlock.lock_feet = real[2]  # the variant's patch outlives its run
    assert (pmg.sampler.sample_with, pmg.sampler.output) == real[:2]
    rec, rep, var = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("rec", "rep", "var"))
    for key in ("mpjpe_m", "mpjpe_root_relative_m", "foot_skating", "keyframe_error_m", "text_travel"):
        assert rep[key] == rec[key], key
    assert var["foot_skating"]["pmg_k3"] != rec["foot_skating"]["pmg_k3"]
    assert var["keyframe_error_m"]["pmg_k3"]["max"] < 1e-4
    with pytest.raises(SystemExit, match="replay with the record.s pmg-eval arguments"):
        R.main(["replay", str(store), "--", *[a if a != "2" else "1" for a in args]])
    assert (pmg.sampler.sample_with, pmg.sampler.output) == real[:2]


def test_replay_eval_replays_the_recorded_arguments_and_compares_a_variant(synth, tmp_path, capsys):
    """A store keeps its pmg-eval arguments: replay without arguments reproduces the
    record's figures (and does not overwrite its --json); compare replays each store as
    checked out and with a variant, in the same command, grouped by data, placement and K."""
    R = load_script("replay_eval")
    args = ["--bundle", str(TINY), "--data", str(synth), "--clips", "2", "--control-seeds", "1", "--control-frames",
            "40", "--steps", "3", "--threads", "1", "--travel-seeds", "1", "--travel-frames", "40",
            "--travel-prompts", "1", "--no-figure", "--quiet"]
    rec_json = tmp_path / "rec.json"
    stores = []
    for placement, k in (("random", "1"), ("random", "3"), ("ends", "3")):
        store = tmp_path / f"{placement}{k}.pkl"
        R.main(["record", str(store), "--", *args, "--stages", k, "--placement", placement, "--json", str(rec_json)])
        stores.append(str(store))
    rec = json.loads(rec_json.read_text())  # the 'ends' record
    assert R.replay_args(["--json", "a.json", "--seed", "1", "--results=r.md", "--write-manifest", "--figure", "f.png"]) \
        == ["--seed", "1"]
    before = rec_json.stat().st_mtime_ns
    assert R.main(["replay", stores[2]]) == 0
    assert rec_json.stat().st_mtime_ns == before  # the recorded --json is left out
    variant = tmp_path / "nolock.py"
    variant.write_text("import pmg.footlock as L\nL.lock_feet = lambda p, contact, given, lengths: p\n")
    out = tmp_path / "cmp.json"
    capsys.readouterr()
    assert R.main(["compare", "--variant", str(variant), "--json", str(out), *stores]) == 0
    table = capsys.readouterr().out
    res = json.loads(out.read_text())
    g = json.loads((TINY / "manifest.json").read_text())["defaults"]["guidance"]
    # stores of other K values are other groups (their columns differ)
    assert set(res) == {f"{synth.name} random, guidance {g:g}, K 1", f"{synth.name} random, guidance {g:g}, K 3",
                        f"{synth.name} ends, guidance {g:g}, K 3"}
    assert list(res[f"{synth.name} random, guidance {g:g}, K 1"]["error_cm"]["given_1"]) == ["pmg_k1", "lerp"]
    ends = res[f"{synth.name} ends, guidance {g:g}, K 3"]
    assert ends["stores"] == 1
    for gk, e in ends["error_cm"].items():  # the checked-out replay is the record
        assert e["pmg_k3"]["base"] == round(100 * rec["mpjpe_m"][gk]["pmg_k3"], 2)
        assert e["lerp"] == round(100 * rec["mpjpe_m"][gk]["lerp"], 2)
    slide = ends["all_given"]["slide_speed_mps"]["pmg_k3"]
    assert slide["base"] == round(rec["quality"]["all_given"]["pmg_k3"]["slide_speed_mps"], 3)
    assert slide["variant"] != slide["base"]  # the variant ran, in its own process
    assert f"| {synth.name} ends, guidance {g:g}, K 3 | 1 | pmg_k3 |" in table
    with pytest.raises(SystemExit):
        R.main(["compare", *stores])  # no variant
    old = tmp_path / "old.pkl"
    with open(old, "wb") as f:
        pickle.dump([], f)
    with pytest.raises(SystemExit, match="format 1"):
        R.main(["compare", "--variant", str(variant), str(old)])


def test_unseen_eval_pools_the_done_when_figures_of_several_seeds(synth, tmp_path, capsys):
    """scripts/unseen_eval.py: one pmg-eval run per seed (new placements of the given
    frames), each criterion's values averaged over the seeds and its rule applied to the
    means; 'every seed' is the AND of the seeds' own verdicts; runs of other settings are
    refused."""
    U = load_script("unseen_eval")
    out = tmp_path / "unseen.json"
    rc = U.main(["--bundle", str(TINY), "--data", str(synth), "--seeds", "2", "--threads", "1", "--json", str(out),
                 "--", "--steps", "3", "--control-frames", "40", "--travel-frames", "40"])
    assert rc == 0
    res = json.loads(out.read_text())
    runs, rows = res["runs"], res["rows"]
    assert res["seeds"] == [0, 1] and [r["settings"]["seed"] for r in runs] == [0, 1]
    assert runs[0]["mpjpe_m"] != runs[1]["mpjpe_m"]  # other placements, other noise
    assert [r["criterion"] for r in rows] == [c["criterion"] for c in runs[0]["done_when"]]
    for i, row in enumerate(rows):
        seeds = [r["done_when"][i] for r in runs]
        assert row["holds_per_seed"] == [c["holds"] for c in seeds]
        assert row["every_seed"] == all(c["holds"] is True for c in seeds)
    err2 = rows[0]
    assert err2["criterion"].startswith("mean joint error") and "2 given frames" in err2["criterion"]
    for k in ("pmg_k1", "pmg_k3", "lerp"):
        assert err2["over_seeds"][k] == pytest.approx(np.mean([r["mpjpe_m"]["given_2"][k] for r in runs]))
    assert err2["mean_holds"] == (max(err2["over_seeds"]["pmg_k1"], err2["over_seeds"]["pmg_k3"])
                                  <= err2["over_seeds"]["lerp"])
    kf = next(r for r in rows if r["criterion"].startswith("keyframes met"))
    assert kf["over_seeds"]["max_m"] == max(r["done_when"][rows.index(kf)]["values"]["max_m"] for r in runs)
    assert "| criterion | seed 0 | seed 1 |" in capsys.readouterr().out
    other = json.loads(json.dumps(runs[1]))
    other["done_when"] = other["done_when"][1:]
    with pytest.raises(ValueError, match="Done-when rows differ"):
        U.aggregate([runs[0], other])


def test_walk_stance_share_tells_a_planted_foot_from_one_that_slides_with_the_body():
    """scripts/walk_stance.py: over an ankle's contact span, 1 when the foot moves with the
    body, 0 when it stays where it was planted; NaN with no span long enough."""
    W = load_script("walk_stance")
    n = 20
    body = np.repeat(_pose()[None], n, axis=0).astype(np.float64)
    body[..., 2] += 0.05 * np.arange(n)[:, None]  # the whole body carried along +Z
    contact = np.zeros((n, 4))
    contact[2:12, 0] = 1.0  # the left ankle (joint 7) in contact for 10 frames
    assert W.stance_share(body, contact) == pytest.approx(1.0)
    planted = body.copy()
    planted[2:12, 7] = planted[2, 7]  # ... and now it stays where it was put down
    assert W.stance_share(planted, contact) == pytest.approx(0.0)
    flicker = np.zeros((n, 4))
    flicker[2:2 + W.MIN_SPAN - 1, 0] = 1.0
    assert np.isnan(W.stance_share(body, flicker))


def test_walk_stance_runs_on_the_tiny_bundle_and_measures_a_variant(synth, tmp_path, capsys):
    """The script end to end: one row per prompt and seed; a variant without the foot lock
    changes the returned motion's slide but not the stance share, which is measured before
    the lock; --real-prefix gives the data's swing peaks (every clip for the empty prefix,
    their count that of swing_peaks over them)."""
    import pmg.footlock

    W = load_script("walk_stance")
    real = pmg.footlock.lock_feet
    args = ["--bundle", str(TINY), "--prompt", "a person walks forward", "--frames", "40", "--seeds", "2",
            "--threads", "1"]
    assert W.main([*args, "--data", str(synth), "--real-prefix", "", "--json", str(tmp_path / "a.json")]) == 0
    variant = tmp_path / "nolock.py"
    variant.write_text("import pmg.footlock as L\nL.lock_feet = lambda p, contact, given, lengths: p\n")
    try:
        assert W.main([*args, "--variant", str(variant), "--json", str(tmp_path / "b.json")]) == 0
    finally:
        pmg.footlock.lock_feet = real
    real = json.loads((tmp_path / "a.json").read_text())["real_swing_peaks_m"]
    assert real == W.real_swing_peaks(synth, "") and len(real) > 0
    a, b = (json.loads((tmp_path / f"{x}.json").read_text())["rows"] for x in "ab")
    assert [(r["prompt"], r["seed"]) for r in a] == [("a person walks forward", 0), ("a person walks forward", 1)]
    assert all(set(r) >= {"travel_m", "slide_m_s", "root_acc", "joint_acc", "stance_share", "swing_peaks_m"}
               for r in a)
    assert [r["stance_share"] for r in a] == [r["stance_share"] for r in b]
    assert [r["slide_m_s"] for r in a] != [r["slide_m_s"] for r in b]
    assert "| a person walks forward |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        W.main([*args, "--real-prefix", "a person"])  # no --data to take the clips from


def test_error_breakdown_splits_the_error_by_region_part_and_lerp_bin():
    """A root that walks 5 cm per frame along +Z and swerves 10 cm (a sine) between the
    given frames 10 and 20, the pose fixed: lerp misses the swerve between them and holds
    the root beyond; a "model" that is the real motion between them and holds beyond as
    lerp does is 0 between, lerp's own figures beyond, and wins the placement."""
    B = load_script("error_breakdown")
    n = 40
    t = np.arange(n)
    real = np.repeat((_pose() - _pose()[0] * np.array([1.0, 0.0, 1.0]))[None], n, axis=0)
    swerve = np.where((t >= 10) & (t <= 20), 0.1 * np.sin(np.pi * (t - 10) / 10), 0.0)
    real[..., 0] += swerve[:, None]
    real[..., 2] += 0.05 * t[:, None]
    frames = [10, 20]
    lerp = E.lerp_baseline(n, frames, real[frames])
    model = lerp.copy()
    model[10:21] = real[10:21]
    res = B.breakdown([{"given": 2, "column": "pmg_k3", "frames": frames, "motion": model, "real": real}])
    regs = res["given_2"]["regions"]
    assert [regs["lerp"][r]["frames"] for r in B.REGIONS] == [10, 9, 19]
    assert regs["pmg_k3"]["between"]["joint"] == 0.0
    assert regs["lerp"]["between"]["root_xz"] == pytest.approx(100 * swerve[11:20].mean(), abs=0.01)
    assert regs["lerp"]["between"]["pose"] == 0.0  # the swerve is all in the root
    for r in ("before", "after"):
        assert regs["pmg_k3"][r] == regs["lerp"][r]
        assert regs["lerp"][r]["root_xz"] > 0 and regs["lerp"][r]["pose"] == 0.0
    grp = res["given_2"]["by_lerp_error"]["pmg_k3"]
    assert sum(v["placements"] for v in grp.values()) == 1
    (only,) = [v for v in grp.values()]
    assert only["model_wins"] == 1.0 and only["model"] < only["lerp"]
    assert "| pmg_k3 | between | 9 |" in B.render(res)
    placement = [{"given": 2, "column": "pmg_k3", "frames": frames, "motion": model, "real": real}]
    assert B.breakdown(placement, lerp_below=1000.0) == res
    assert B.breakdown(placement, lerp_below=only["lerp"] - 0.01) == {}  # lerp's error is not below it


def test_foot_lift_times_the_lift_of_a_foot_planted_at_a_given_frame(tmp_path, capsys):
    """scripts/foot_lift.py: at given frame 10 the left ball is down in both motions; the
    take lifts it 6 frames later, the model 2 frames later (earlier by more than 3). The
    right ball is down there too but never rises before the next given frame in the
    model: left out. At given frame 20 neither ball is down: nothing to time."""
    F = load_script("foot_lift")
    n = 30
    real = np.repeat(_pose()[None], n, axis=0)
    real[..., 1] += 0.5  # every joint well above the floor ...
    real[:, [10, 11], 1] = 0.02  # ... but the balls
    model = real.copy()
    real[16:, 10, 1] = 0.12
    model[12:, 10, 1] = 0.12
    real[14:, 11, 1] = 0.12  # the model keeps the right ball down until frame 20
    model[21:, 11, 1] = 0.12
    real[20:, [10, 11], 1] = 0.12
    placement = {"given": 2, "column": "pmg_k3", "frames": [10, 20], "motion": model, "real": real}
    assert F.lift_frames(real, 10, 20, 10, 0.05) == 6 and F.lift_frames(model, 10, 20, 11, 0.05) is None
    res = F.timing([placement])
    assert res == {"given_2": {"pmg_k3": {"feet": 1, "real_median": 6.0, "real_mean": 6.0, "model_median": 2.0,
                                          "model_mean": 2.0, "later": 0.0, "earlier": 1.0}}}
    assert F.timing([placement], slack=4)["given_2"]["pmg_k3"]["earlier"] == 0.0  # 4 frames is within the slack
    assert "| 2 | pmg_k3 | 1 | 6 | 6.0 | 2 | 2.0 | 0.0 | 1.0 |" in F.render(res, 3)
    with pytest.raises(SystemExit, match="after --"):
        F.main(["--seeds", "2"])
    with pytest.raises(SystemExit, match="--height must be positive"):
        F.main(["--height", "0", "--"])


def test_error_breakdown_on_a_pmg_eval_run_of_the_tiny_bundle(synth, tmp_path, capsys):
    """End to end: every count of given frames, every K and lerp, the regions' frames
    summing to pmg-eval's own count of frames that were not given; a replay of stored
    samples gives the same breakdown."""
    B = load_script("error_breakdown")
    R = load_script("replay_eval")
    args = ["--bundle", str(TINY), "--data", str(synth), "--clips", "2", "--control-seeds", "1", "--control-frames",
            "40", "--steps", "3", "--threads", "1", "--travel-seeds", "1", "--travel-frames", "40",
            "--travel-prompts", "1", "--no-figure", "--quiet"]
    store = tmp_path / "samples.pkl"
    R.main(["record", str(store), "--", *args, "--json", str(tmp_path / "rec.json")])
    assert B.main(["--json", str(tmp_path / "a.json"), "--", *args]) == 0
    assert B.main(["--replay", str(store), "--json", str(tmp_path / "b.json"), "--", *args]) == 0
    a, b = (json.loads((tmp_path / f"{x}.json").read_text()) for x in "ab")
    rec = json.loads((tmp_path / "rec.json").read_text())
    assert a == b
    assert set(a) == {f"given_{g}" for g in E.GIVEN_COUNTS}
    for g in E.GIVEN_COUNTS:
        regs = a[f"given_{g}"]["regions"]
        assert set(regs) == {"pmg_k1", "pmg_k3", "lerp"}
        for col in regs:
            assert sum(regs[col][r]["frames"] for r in B.REGIONS) == rec["mpjpe_m"][f"given_{g}"]["frames"]
    assert "## given 2 frames" in capsys.readouterr().out
    # --seeds 2 pools the runs of --seed 0 and --seed 1
    assert B.main(["--json", str(tmp_path / "s1.json"), "--", *args, "--seed", "1"]) == 0
    assert B.main(["--seeds", "2", "--json", str(tmp_path / "both.json"), "--", *args]) == 0
    s1, both = (json.loads((tmp_path / f"{x}.json").read_text()) for x in ("s1", "both"))
    for g in E.GIVEN_COUNTS:
        frames = [sum(r[f"given_{g}"]["regions"]["lerp"][x]["frames"] for x in B.REGIONS) for r in (a, s1, both)]
        assert frames[2] == frames[0] + frames[1]
    with pytest.raises(SystemExit, match="--variant needs --replay"):
        B.main(["--variant", "x.py", "--", *args])
    with pytest.raises(SystemExit, match="--seeds"):
        B.main(["--seeds", "2", "--", *args, "--seed", "3"])


def test_loo_blend_fits_the_trust_the_hidden_frames_earn():
    """scripts/loo_blend.py: the least-squares weight of lerp + w (model - lerp) at the
    hidden frames, clipped to [0, 1]; the path's and the pose's apart; the blend passes
    through a keyframe, where the model and lerp agree."""
    L = load_script("loo_blend")
    rng = np.random.default_rng(0)
    lerp, model = rng.normal(size=(2, 3, 22, 3))
    assert L.selfcheck.fit_trust(model, lerp, lerp + 0.3 * (model - lerp)) == pytest.approx(0.3)
    assert L.selfcheck.fit_trust(model, lerp, lerp - (model - lerp)) == 0.0  # the model points away from the truth
    assert L.selfcheck.fit_trust(model, lerp, model + 2 * (model - lerp)) == 1.0
    assert L.selfcheck.fit_trust(lerp, lerp, model) == 1.0  # nothing to weigh
    # the real motion is lerp moved along the model's root path; a model with that path and
    # a pose off by noise (nothing in the root's XZ) earns the path's trust, not the pose's
    real = lerp + L.root_path(model) - L.root_path(lerp)
    off = rng.normal(size=real.shape)
    off[:, 0, [0, 2]] = 0.0
    w = L.weights([(real[i] + off[i], lerp[i], real[i]) for i in range(3)])
    assert w["path"] == pytest.approx(1.0) and w["pose"] == pytest.approx(0.0, abs=1e-9)
    w = L.weights([(real[i], lerp[i], real[i]) for i in range(3)])
    assert w == {"one": 1.0, "path": 1.0, "pose": 1.0}
    assert L.weights([]) == {"one": 1.0, "path": 1.0, "pose": 1.0}
    b = L.blend(model, lerp, 0.25, 0.75)
    np.testing.assert_allclose(L.root_path(b), L.root_path(lerp + 0.25 * (model - lerp)), atol=1e-12)
    np.testing.assert_allclose(b - L.root_path(b), (lerp + 0.75 * (model - lerp)) - L.root_path(lerp + 0.75 * (model - lerp)),
                               atol=1e-12)
    np.testing.assert_allclose(L.blend(lerp, lerp, 0.3, 0.6), lerp)


def test_loo_blend_runs_on_the_tiny_bundle(synth, tmp_path, capsys):
    """End to end: 1 + g generations per placement, the fixed blends at 1 and 0 are the
    model's and lerp's columns, and lerp's column is pmg-eval's own lerp figure."""
    L = load_script("loo_blend")
    out = tmp_path / "loo.json"
    assert L.main(["--bundle", str(TINY), "--data", str(synth), "--clips", "2", "--counts", "2,4", "--fixed", "1,0",
                   "--json", str(out), "--quiet"]) == 0
    res = json.loads(out.read_text())
    assert set(res) == {"given_2", "given_4"}
    for r in res.values():
        e = r["joint_error_cm"]
        assert r["placements"] == 2
        assert e["fixed_1"] == e["model"] and e["fixed_0"] == e["lerp"]
        assert r["joint_acceleration"]["fixed_1"] == r["joint_acceleration"]["model"]
        assert all(0.0 <= v <= 1.0 for v in r["mean_weight"].values())
    rec = {}
    model = E.load_model(bundle=str(TINY), threads=1)
    for g in (2, 4):
        clips, _ = E.load_clips(synth, "test", 2, max(model.min_frames, 5), model.max_frames, 0)
        errs = []
        for ci, c in enumerate(clips):
            fr = E.given_frames(len(c.joints), g, 0, ci)
            other = [t for t in range(len(c.joints)) if t not in fr]
            errs.append(E.joint_errors(E.lerp_baseline(len(c.joints), fr, c.joints[fr])[other], c.joints[other]).reshape(-1))
        rec[g] = round(100 * float(np.concatenate(errs).mean()), 2)
    assert res["given_2"]["joint_error_cm"]["lerp"] == rec[2] and res["given_4"]["joint_error_cm"]["lerp"] == rec[4]
    assert "| joint error (cm) |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        L.main(["--bundle", str(TINY), "--data", str(synth), "--fixed", "1.5"])


def test_replay_eval_replays_a_store_from_before_the_self_check_without_it(tmp_path):
    """A store of format 2 was recorded before pmg-eval ran the self-check by default: its
    recorded arguments come back with --no-self-check (once), so its calls still answer."""
    R = load_script("replay_eval")
    old = tmp_path / "old.pkl"
    with open(old, "wb") as f:
        pickle.dump({"format": "replay_eval/2", "argv": ["--bundle", "B", "--seed", "3"], "calls": []}, f)
    assert R.load_store(old) == (["--bundle", "B", "--seed", "3", "--no-self-check"], [])
    with open(old, "wb") as f:
        pickle.dump({"format": "replay_eval/2", "argv": ["--no-self-check"], "calls": []}, f)
    assert R.load_store(old) == (["--no-self-check"], [])
    with open(old, "wb") as f:
        pickle.dump({"format": "replay_eval/9", "argv": [], "calls": []}, f)
    with pytest.raises(SystemExit, match="replay_eval/9"):
        R.load_store(old)


def test_stage_costs_runs_the_shipped_output_stages_one_at_a_time():
    """scripts/stage_costs.py: its last stage is pmg.output's canonical joints at the same
    trust (so its per-stage figures decompose what ships); at trust 0 the motion before
    the skeleton is the given frames' smooth interpolation (pmg.selfcheck.blend's)."""
    from pmg.motion import interpolate_smooth
    from pmg.output import canonical_joints

    S = load_script("stage_costs")
    b = load_bundle(TINY)
    gdir = TINY / "golden"
    case = next(c for c in json.loads((gdir / "cases.json").read_text())["cases"] if len(c["keyframes"]) >= 2)
    raw = np.load(gdir / case["files"]["features"]).astype(np.float64) * b.std + b.mean
    given = np.load(gdir / case["files"]["stage_of_frame"]) == 0
    for w in (0.0, 0.4, 1.0):
        cols = S.stage_by_stage(raw, given, w, b.contact_height)
        want = canonical_joints(raw, given, contact_height=b.contact_height, trust_weight=w)
        np.testing.assert_allclose(cols["floor"], want, atol=1e-12)
        assert list(cols) == ["blend", "skeleton", "lock", "swings", "floor", "floor_only"]
    blend = S.stage_by_stage(raw, given, 0.0, b.contact_height)["blend"]
    frames = np.nonzero(given)[0]
    np.testing.assert_allclose(blend, interpolate_smooth(len(raw), frames, blend[frames]), atol=1e-12)
