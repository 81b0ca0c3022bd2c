"""pmg.captions and pmg.importer (pmg-import-bvh)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from pmg import bvh
from pmg import captions as cap
from pmg import importer
from shared_folder import SHARED

BANDAI = SHARED / "data" / "bandai-namco-motion" / "dataset"
DOCS = Path(__file__).resolve().parents[2] / "docs" / "data.md"


def _labels(kind: str) -> set[str]:
    out = set()
    for f in sorted(BANDAI.glob(f"*/cfg/{kind}_label.txt")):
        for line in f.read_text().split():
            out.add(line.split("_", 1)[1])
    return out


# ------------------------------------------------------------------------------ captions


def test_captions_deterministic_and_distinct():
    a = cap.make_captions("walk", "tired", "dataset-1_walk_tired_001", 3)
    b = cap.make_captions("walk", "tired", "dataset-1_walk_tired_001", 3)
    assert a == b and len(a) == 3 and len(set(a)) == 3
    # different clips of the same labels get different picks (over a handful of ids)
    sets = {tuple(cap.make_captions("walk", "tired", f"dataset-1_walk_tired_{i:03d}", 3)) for i in range(8)}
    assert len(sets) > 1
    # the style shows up: every caption carries a style word (tired has no plain frame)
    for c in a:
        assert re.search(r"tired|weary|wearily", c), c
    # varied: not all captions from one frame
    assert any(c.startswith(("a tired", "a weary")) for c in a) or len({c.split()[0] for c in a}) > 1


def test_captions_known_phrasing():
    cs = cap.make_captions("wave-left-hand", "elderly", "dataset-2_wave-left-hand_elderly_003", 12)
    texts = [t for t, _ in cap.candidates("wave-left-hand", "elderly")]
    assert "someone waves with the left hand in an elderly way" in texts
    assert "a tired person walks forward" in [t for t, _ in cap.candidates("walk", "tired")]
    assert len(cs) == 12 and all("left hand" in c for c in cs)
    # normal: plain captions without style words are possible
    assert "a person walks forward" in [t for t, _ in cap.candidates("walk", "normal")]


def test_mirrored_captions():
    cid = "dataset-2_walk-turn-left_normal_004"
    orig = cap.make_captions("walk-turn-left", "normal", cid, 3)
    mir = cap.make_captions("walk-turn-left", "normal", cid, 3, mirrored=True)
    assert [cap.mirror_text(c) for c in orig] == mir
    assert all("left" in c and "right" not in c for c in orig)
    assert all("right" in c and "left" not in c for c in mir)
    assert cap.mirror_text("Left hand then RIGHT, leftward; clockwise") == "Right hand then LEFT, rightward; counterclockwise"
    assert cap.mirror_text("a person walks forward") == "a person walks forward"
    assert cap.mirror_label("wave-left-hand") == "wave-right-hand"
    assert cap.mirror_label("walk-turn-right") == "walk-turn-left"
    assert cap.mirror_label("bow") == "bow"


def test_unknown_labels():
    with pytest.raises(cap.CaptionError, match="unknown content label 'fly'"):
        cap.make_captions("fly", "normal", "x")
    with pytest.raises(cap.CaptionError, match="unknown style label 'sleepy'"):
        cap.make_captions("walk", "sleepy", "x")


def test_tokens_and_text_line():
    line = cap.text_line("a tired person walks forward")
    assert line == "a tired person walks forward#a/DET tired/ADJ person/NOUN walks/VERB forward/ADV#0.0#0.0"
    assert line.count("#") == 3


@pytest.mark.skipif(not BANDAI.exists(), reason="Bandai Namco data not present")
def test_every_dataset_label_has_templates_and_docs():
    t = cap.load_templates()
    contents, styles = _labels("content"), _labels("style")
    assert len(contents) == 25 and len(styles) == 19
    assert contents <= set(t.contents), contents - set(t.contents)
    assert styles <= set(t.styles), styles - set(t.styles)
    for c in contents:
        for s in styles:
            assert len(cap.make_captions(c, s, f"{c}_{s}", 3)) == 3
    if DOCS.exists():
        doc = DOCS.read_text()
        for label in contents | styles:
            assert f"`{label}`" in doc, f"docs/data.md does not list {label}"


def test_every_word_has_a_part_of_speech():
    t = cap.load_templates()
    v = cap.vocabulary(t)
    untagged = [w for w in v["words"] if w not in t.pos and not w.endswith("ly")]
    assert not untagged, untagged
    if DOCS.exists():
        doc = DOCS.read_text()
        missing = [w for w in v["words"] if not re.search(rf"\b{w}\b", doc)]
        assert not missing, f"docs/data.md lacks words {missing}"


# ------------------------------------------------------------------------------ splits


def _clips(n_styles=7, takes=20, content="walk", group="dataset-2"):
    return [importer.Clip(id=f"{group}_{content}_s{s}_{t:03d}", path="", group=group, content=content,
                          style=f"s{s}", take=f"{t:03d}") for s in range(n_styles) for t in range(takes)]


def test_assign_splits_deterministic_and_balanced():
    clips = _clips() + _clips(content="run", takes=3)
    a = importer.assign_splits(clips)
    b = importer.assign_splits(list(reversed(clips)))
    assert a == b  # order of discovery does not matter
    walk = [a[c.id] for c in clips if c.content == "walk"]
    assert walk.count("test") == 14 and walk.count("val") == 14 and walk.count("train") == 112
    # interleaved over styles: each style gets 2 test clips
    for s in range(7):
        assert sum(1 for c in clips if c.content == "walk" and c.style == f"s{s}" and a[c.id] == "test") == 2
    # a lone clip of a stratum stays in train
    lone = [importer.Clip(id="g_kick_normal_001", path="", group="g", content="kick", style="normal", take="001")]
    assert importer.assign_splits(lone) == {"g_kick_normal_001": "train"}


def test_windows():
    assert importer.windows(100, 196) == [(0, 101)]
    assert importer.windows(196, 196) == [(0, 197)]
    w = importer.windows(318, 196)
    assert w == [(0, 160), (159, 319)]
    w = importer.windows(1266, 196)
    assert len(w) == 7 and all(b - a - 1 <= 196 for a, b in w)
    assert w[0][0] == 0 and w[-1][1] == 1267
    assert all(w[i][1] - 1 == w[i + 1][0] for i in range(len(w) - 1))
    assert importer.windows(1266, 0) == [(0, 1267)]


def test_select_subset():
    clips = _clips(takes=10)
    sub = importer.select_subset(clips, 7, None)
    assert len(sub) == 7 and len({c.style for c in sub}) > 3
    assert [c.id for c in importer.select_subset(clips, None, ["*_s3_00[12]"])] == [
        "dataset-2_walk_s3_001", "dataset-2_walk_s3_002"]


# ------------------------------------------------------------------------------ end to end

E2E = [
    "Bandai-Namco-Research-Motiondataset-2/data/dataset-2_wave-left-hand_normal_001.bvh.gz",
    "Bandai-Namco-Research-Motiondataset-2/data/dataset-2_raise-up-right-hand_active_001.bvh.gz",
    "Bandai-Namco-Research-Motiondataset-1/data/dataset-1_slash_normal_002.bvh.gz",  # 319 frames at 20 fps
]


@pytest.mark.skipif(not all((BANDAI / p).exists() for p in E2E), reason="Bandai Namco data not present")
def test_import_end_to_end(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    for p in E2E:
        (src / Path(p).name).symlink_to(BANDAI / p)
    (src / "dataset-9_walk_normal_001.bvh").write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n}\n")
    (src / "not_labelled.bvh").write_text("x")
    (src / "dataset-9_fly_normal_001.bvh").write_text("x")
    out = tmp_path / "out"
    rc = importer.main(["--src", str(src), "--map", "bandai_namco", "--out", str(out), "--mirror"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "imported 3 of 6 clips" in printed
    assert "dataset-9_walk_normal_001" in printed and "expected a number" in printed  # reported
    assert "not a <group>_<content>_<style>_<take>" not in printed

    summary = json.loads((out / "import_summary.json").read_text())
    assert summary["clips_imported"] == 3 and summary["clips_skipped"] == 3
    sk = summary["skipped"]
    assert re.match(r".*dataset-9_walk_normal_001\.bvh:5: expected a number", sk["dataset-9_walk_normal_001"])
    assert "file name" in sk["not_labelled"]
    assert "unknown content label 'fly'" in sk["dataset-9_fly_normal_001"]

    ids = (out / "all.txt").read_text().split()
    expect = {"dataset-2_wave-left-hand_normal_001", "dataset-2_raise-up-right-hand_active_001",
              "dataset-1_slash_normal_002_w0", "dataset-1_slash_normal_002_w1"}
    assert set(ids) == expect | {"M" + i for i in expect}
    split_ids = sum(((out / f"{s}.txt").read_text().split() for s in ("train", "val", "test")), [])
    assert sorted(split_ids) == sorted(ids)
    assert summary["windowed_clips"] == 1 and summary["max_sample_frames"] <= 196

    for i in ids:
        v = np.load(out / "new_joint_vecs" / f"{i}.npy")
        j = np.load(out / "new_joints" / f"{i}.npy")
        assert v.dtype == np.float32 and v.ndim == 2 and v.shape[1] == 263 and np.all(np.isfinite(v))
        assert j.shape == (v.shape[0], 22, 3)
        assert abs(j[:, :, 1].min()) < 0.02  # on the floor
        assert np.all(j[:, 15, 1] > j[:, 0, 1])  # head above pelvis
        np.testing.assert_allclose(j[0, 0, [0, 2]], 0, atol=1e-5)  # starts at the origin
        lines = (out / "texts" / f"{i}.txt").read_text().splitlines()
        assert len(lines) == 3
        for line in lines:
            c, toks, a, b = line.split("#")
            assert (a, b) == ("0.0", "0.0") and c and all("/" in t for t in toks.split())
    w0 = np.load(out / "new_joint_vecs" / "dataset-1_slash_normal_002_w0.npy")
    w1 = np.load(out / "new_joint_vecs" / "dataset-1_slash_normal_002_w1.npy")
    assert len(w0) + len(w1) == 318

    # mirrored text and motion: the left hand waves in the original, the right in the mirror
    t = (out / "texts" / "dataset-2_wave-left-hand_normal_001.txt").read_text()
    tm = (out / "texts" / "Mdataset-2_wave-left-hand_normal_001.txt").read_text()
    assert "left" in t and "right" not in t.split("#")[0]
    assert tm == cap.mirror_text(t)
    j = np.load(out / "new_joints" / "dataset-2_wave-left-hand_normal_001.npy")
    jm = np.load(out / "new_joints" / "Mdataset-2_wave-left-hand_normal_001.npy")
    assert j[:, 20, 1].max() > j[:, 21, 1].max() + 0.3  # left wrist (20) goes up
    assert jm[:, 21, 1].max() > jm[:, 20, 1].max() + 0.3  # right wrist (21) in the mirror

    # the same split for a clip and its mirror and windows
    split_of = {i: s for s in ("train", "val", "test") for i in (out / f"{s}.txt").read_text().split()}
    for i in expect:
        assert split_of[i] == split_of["M" + i]
    assert split_of["dataset-1_slash_normal_002_w0"] == split_of["dataset-1_slash_normal_002_w1"]

    # an existing import is protected
    with pytest.raises(SystemExit, match="--overwrite"):
        importer.main(["--src", str(src), "--map", "bandai_namco", "--out", str(out)])

    # pmg.data can load it (when it exists)
    try:
        from pmg import data as pdata  # noqa: F401
    except ImportError:
        return
    assert summary["mean_std"]["split"] == "train"
    m, s = pdata.load_mean_std(out)
    assert m.shape == (267,) and s.shape == (267,) and np.all(np.isfinite(m)) and np.all(s > 0)
    samples, clips, counts = pdata.build_samples(out, "train")
    assert counts["ids"] == 8 and counts["clips_kept"] >= 6  # the raise-hand clip is < 40 frames
    ds = pdata.MotionDataset(out, "train", seed=0)
    item = ds[0]
    assert item["motion"].shape[1] == 267 and item["text"]
    assert pdata.MotionDataset(out, "train", seed=0, min_frames=10).counts["clips_kept"] == 8


def test_import_with_captions_of_ones_own(tmp_path, capsys):
    """--texts: clips of any file name take their captions from the file (every line of
    theirs, in order; mirrored with the side words swapped); a clip it does not caption
    needs a labelled name; a file that captions a clip not under --src, or has a malformed
    line, stops the import with the file and line."""
    src = tmp_path / "src"
    src.mkdir()
    (src / "studio_take_7.bvh.gz").symlink_to(BANDAI / E2E[0])  # the left-hand wave, renamed
    (src / "uncaptioned.bvh.gz").symlink_to(BANDAI / E2E[1])
    texts = tmp_path / "texts.tsv"
    texts.write_text("studio_take_7\tsomeone waves with the left hand\n\n"
                     "studio_take_7\ta person greets with their left arm\n")
    out = tmp_path / "out"
    rc = importer.main(["--src", str(src), "--map", "bandai_namco", "--out", str(out), "--mirror",
                        "--texts", str(texts)])
    assert rc == 0
    summary = json.loads((out / "import_summary.json").read_text())
    assert summary["clips_imported"] == 1
    assert not [c for c in summary["clips"] if c["id"] == "studio_take_7"][0]["warnings"]
    assert "--texts has no caption for it" in summary["skipped"]["uncaptioned"]
    assert set((out / "all.txt").read_text().split()) == {"studio_take_7", "Mstudio_take_7"}
    lines = (out / "texts" / "studio_take_7.txt").read_text().splitlines()
    assert [line.split("#")[0] for line in lines] == ["someone waves with the left hand",
                                                        "a person greets with their left arm"]
    assert lines[0] == cap.text_line("someone waves with the left hand")  # word/POS tokens, as HumanML3D
    mirrored = [line.split("#")[0] for line in (out / "texts" / "Mstudio_take_7.txt").read_text().splitlines()]
    assert mirrored == ["someone waves with the right hand", "a person greets with their right arm"]
    j = np.load(out / "new_joints" / "studio_take_7.npy")
    assert j[:, 20, 1].max() > j[:, 21, 1].max() + 0.3  # the same motion: the left wrist goes up
    capsys.readouterr()

    for body, words in (("studio_take_7 no tab\n", r"texts\.tsv:1: expected '<clip id><TAB><caption>'"),
                        ("studio_take_7\t\n", r"texts\.tsv:1: expected"),
                        ("\nstudio_take_7\ta #hash\n", r"texts\.tsv:2: a caption may not contain '#'"),
                        ("\n", r"texts\.tsv: no captions"),
                        ("studio_take_7\twaves\nnot_here\twaves\n", r"captions clips that are not under .*: not_here")):
        texts.write_text(body)
        rc = importer.main(["--src", str(src), "--map", "bandai_namco", "--out", str(tmp_path / "o2"),
                            "--texts", str(texts)])
        assert rc == 2
        assert re.search(words, capsys.readouterr().err), body
    assert not (tmp_path / "o2").exists()  # nothing written


def test_import_drops_a_leading_t_pose(tmp_path):
    """A take whose first frame is the rig's T-pose (a CC_Base conversion, 13 frames at 60
    fps) is imported from its second frame, with a warning."""
    from test_bvh import _cc_bvh

    src = tmp_path / "src"
    src.mkdir()
    (src / "cc_take.bvh").write_text(_cc_bvh(frames=13, t_pose_first=True))
    (tmp_path / "t.tsv").write_text("cc_take\ta person stands still\n")
    out = tmp_path / "out"
    assert importer.main(["--src", str(src), "--map", "cc_base", "--out", str(out), "--texts", str(tmp_path / "t.tsv"),
                          "--no-mean-std"]) == 0
    (clip,) = json.loads((out / "import_summary.json").read_text())["clips"]
    assert clip["ok"] and any("T-pose" in w for w in clip["warnings"])
    assert clip["frames_20fps"] == bvh.resample_length(12, 60.0, importer.FPS) == 4  # 13 frames would give 5


def test_import_errors(tmp_path, capsys):
    assert importer.main(["--src", str(tmp_path / "none"), "--map", "bandai_namco", "--out", str(tmp_path / "o")]) == 2
    assert importer.main(["--src", str(tmp_path), "--map", "bandai_namco", "--out", str(tmp_path / "o")]) == 2
    assert importer.main(["--src", str(tmp_path), "--map", "no_such_map", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "is not a folder" in err and "no .bvh" in err and "no_such_map.toml:0: cannot read" in err
