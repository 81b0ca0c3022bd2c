"""``pmg-import-bvh``: labelled BVH clips -> a HumanML3D-layout training set.

::

    pmg-import-bvh --src /work/shared/data/bandai-namco-motion/dataset --map bandai_namco \\
        --out models/data/bandai --mirror [--limit N] [--workers N]

For every ``*.bvh`` / ``*.bvh.gz`` under ``--src`` (file name
``<group>_<content>_<style>_<take>``, e.g. ``dataset-2_walk_normal_001``):

1. BVH -> forward kinematics -> the 22 HumanML3D joints by the joint map (metres, +Y up)
   -> 20 fps by linear interpolation of positions (:mod:`pmg.bvh`).
   A first frame in T-pose before a take that does not stand in one (the rig's rest pose,
   which some conversions put there) is dropped, with a warning.
2. Sanity checks (finite, leg length, head above pelvis, enough frames); a clip that
   fails is skipped and reported with its reason, never dropped silently.
3. Clips with more than ``--max-frames`` (196) feature frames are cut into equal,
   non-overlapping windows ``<id>_w0``, ``<id>_w1``, ... (the HumanML3D loader drops
   clips of 200 frames or more).
4. ``pmg.motion.joints_to_hml`` (retarget to the reference skeleton, floor, frame 0 at the
   origin facing +Z, the 263 features). ``new_joints/<id>.npy`` is ``hml_to_joints`` of
   those features: the retargeted, canonical joints the features decode to, frame for
   frame (N-1 frames, as HumanML3D's ``new_joints``).
5. ``texts/<id>.txt``: ``--captions`` (3) template captions (:mod:`pmg.captions`), one
   ``caption#word/POS ...#0.0#0.0`` line each. ``--texts FILE`` gives a clip its own
   captions instead (lines ``<clip id><TAB><caption>``, one per caption), and so imports
   clips of any file name: takes of another rig or studio, captioned by hand.
6. ``--mirror``: ``M<id>`` from ``pmg.motion.mirror_joints`` of the mapped joints, with
   left/right swapped in its captions.
7. Splits by take (every file is one take; the actors are not labelled): within each
   (group, content) stratum, a SHA-256 order of the clip ids interleaved over styles,
   ``--test-frac`` to test, ``--val-frac`` to val, the rest to train. Windows and the
   mirrored copy follow their source clip, so no test motion is seen in training.
8. ``pmg.data.compute_mean_std(out, "train", min_frames=--stats-min-frames)``; ``import_summary.json`` and a printed
   summary (clips, frames, hours per split, skipped clips with reasons).
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import json
import math
import shutil
import sys
import time
from collections import Counter, defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import bvh as bvhmod
from . import captions as capmod

FPS = 20
SPLITS = ("train", "val", "test")
DEFAULT_MAX_FRAMES = 196
HML_MIN_FRAMES = 40  # HumanML3D's loader drops clips shorter than this


@dataclass
class Clip:
    id: str
    path: str
    group: str
    content: str
    style: str
    take: str


@dataclass
class Result:
    id: str
    ok: bool
    reason: str = ""
    split: str = ""
    content: str = ""
    style: str = ""
    source_frames: int = 0
    source_fps: float = 0.0
    frames_20fps: int = 0  # mapped joint frames at 20 fps (whole clip)
    samples: list = field(default_factory=list)  # [{"id", "frames", "mirrored", "window"}]
    warnings: list = field(default_factory=list)


# ---------------------------------------------------------------------------------------
# Discovery and splits


def parse_clip_name(path: Path) -> Clip | None:
    name = path.name
    for suf in (".bvh.gz", ".bvh"):
        if name.lower().endswith(suf):
            stem = name[: -len(suf)]
            break
    else:
        return None
    parts = stem.split("_")
    if len(parts) != 4 or not all(parts):
        return Clip(id=stem, path=str(path), group="", content="", style="", take="")
    return Clip(id=stem, path=str(path), group=parts[0], content=parts[1], style=parts[2], take=parts[3])


def discover(src: Path) -> list[Clip]:
    files = sorted(p for p in src.rglob("*") if p.is_file() and p.name.lower().endswith((".bvh", ".bvh.gz")))
    clips = [c for c in (parse_clip_name(p) for p in files) if c is not None]
    return sorted(clips, key=lambda c: c.id)


def _h(s: str) -> str:
    return hashlib.sha256(s.encode("utf-8")).hexdigest()


def assign_splits(clips: list[Clip], val_frac: float = 0.1, test_frac: float = 0.1) -> dict[str, str]:
    """Deterministic split of clip ids (one take each) into train / val / test.

    Strata are (group, content). Inside one, clips are ordered by rank within their style
    (SHA-256 of the id), then by a hash of the style, so the first clips cycle over the
    styles; the first ``floor(n * test_frac + 0.5)`` go to test, the next
    ``floor(n * val_frac + 0.5)`` to val, the rest to train. Depends only on the ids."""
    strata: dict[tuple, list[Clip]] = defaultdict(list)
    for c in clips:
        strata[(c.group, c.content)].append(c)
    out: dict[str, str] = {}
    for key in sorted(strata):
        members = strata[key]
        by_style: dict[str, list[Clip]] = defaultdict(list)
        for c in members:
            by_style[c.style].append(c)
        ranked = []
        for style, cs in by_style.items():
            for r, c in enumerate(sorted(cs, key=lambda c: _h(c.id))):
                ranked.append((r, _h("style:" + style), c.id))
        ranked.sort()
        n = len(ranked)
        n_test = int(math.floor(n * test_frac + 0.5))
        n_val = int(math.floor(n * val_frac + 0.5))
        if n_test + n_val >= n:  # keep at least one clip of every stratum for training
            n_test = n_val = 0
        for i, (_, _, cid) in enumerate(ranked):
            out[cid] = "test" if i < n_test else ("val" if i < n_test + n_val else "train")
    return out


def select_subset(clips: list[Clip], limit: int | None, include: list[str] | None) -> list[Clip]:
    if include:
        clips = [c for c in clips if any(fnmatch.fnmatchcase(c.id, pat) for pat in include)]
    if limit is not None and 0 < limit < len(clips):
        # evenly spaced over the sorted ids, so a small subset still spans the labels
        idx = np.unique(np.linspace(0, len(clips) - 1, limit).round().astype(int))
        clips = [clips[i] for i in idx]
    return clips


def windows(n_feat: int, max_frames: int) -> list[tuple[int, int]]:
    """Joint-frame ranges [start, stop) cutting a clip of ``n_feat`` feature frames
    (``n_feat + 1`` joint frames) into ``ceil(n_feat / max_frames)`` equal, non-overlapping
    windows of feature frames; neighbouring windows share one joint frame."""
    if max_frames <= 0 or n_feat <= max_frames:
        return [(0, n_feat + 1)]
    k = math.ceil(n_feat / max_frames)
    cuts = np.linspace(0, n_feat, k + 1).round().astype(int)
    return [(int(a), int(b) + 1) for a, b in zip(cuts[:-1], cuts[1:])]


# ---------------------------------------------------------------------------------------
# One clip (runs in a worker)


@dataclass
class _Job:
    clip: Clip
    split: str
    out: str
    map_path: str
    mirror: bool
    captions: int
    max_frames: int
    min_frames: int
    texts: tuple[str, ...] = ()  # the clip's captions from --texts (else from the templates)


def read_texts(path: Path) -> dict[str, list[str]]:
    """{clip id: [caption, ...]} of a ``--texts`` file: lines ``<clip id><TAB><caption>``,
    one per caption, in order; blank lines are skipped. A caption may not hold ``#``, which
    separates the fields of a HumanML3D text line. Errors name the file and line."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read --texts: {e}") from e
    out: dict[str, list[str]] = {}
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        cid, sep, caption = line.partition("\t")
        cid, caption = cid.strip(), caption.strip()
        if not sep or not cid or not caption:
            raise ValueError(f"{path}:{n}: expected '<clip id><TAB><caption>'")
        if "#" in caption:
            raise ValueError(f"{path}:{n}: a caption may not contain '#' (it separates a HumanML3D text line's fields)")
        out.setdefault(cid, []).append(caption)
    if not out:
        raise ValueError(f"{path}: no captions")
    return out


def is_t_pose(j: np.ndarray) -> bool:
    """Whether joints [22, 3] (+Y up) stand in a T-pose: both wrists within 5 cm of their
    shoulders' height and more than 40 cm out to the side of them."""
    w, s = j[[20, 21]], j[[16, 17]]
    return bool(np.all(np.abs(w[:, 1] - s[:, 1]) < 0.05)
                and np.all(np.linalg.norm((w - s)[:, [0, 2]], axis=1) > 0.4))


def drop_rest_pose(j: np.ndarray) -> tuple[np.ndarray, bool]:
    """(joints [N, 22, 3] without a leading T-pose frame, whether one was dropped). Some
    conversions put the rig's rest pose before the take; the body then jumps from it to
    the take's first pose in one frame. A take whose second frame is a T-pose too keeps
    it (it stands in one)."""
    if len(j) > 1 and is_t_pose(j[0]) and not is_t_pose(j[1]):
        return j[1:], True
    return j, False


def check_joints(j: np.ndarray) -> tuple[str | None, list[str]]:
    """(reason to skip or None, warnings) for mapped joints [N, 22, 3] in metres."""
    warns: list[str] = []
    if not np.all(np.isfinite(j)):
        return "non-finite joint positions", warns
    leg = np.linalg.norm(j[0, 2] - j[0, 5]) + np.linalg.norm(j[0, 5] - j[0, 8])
    if not 0.3 <= leg <= 1.5:
        return (f"implausible leg length {leg:.3g} m (hip-knee-ankle); check unit_scale in the joint map"), warns
    up = float(np.median(j[:, 15, 1] - j[:, 0, 1]))
    if up <= 0:
        return f"head is below the pelvis (median {up:.3f} m); check up_axis in the joint map", warns
    feet_min = float(j[:, [7, 8, 10, 11], 1].min())
    if abs(feet_min - float(j[:, :, 1].min())) > 0.15:
        warns.append(f"lowest joint is not a foot joint ({j[:, :, 1].min():.3f} vs feet {feet_min:.3f} m)")
    return None, warns


def process_clip(job: _Job) -> Result:
    """Import one clip; never raises (failures come back as ``ok=False`` with a reason)."""
    from . import motion

    c = job.clip
    res = Result(id=c.id, ok=False, split=job.split, content=c.content, style=c.style)
    try:
        tmpl = capmod.load_templates()
        if not job.texts:
            if not c.content:
                res.reason = "file name is not <group>_<content>_<style>_<take>, and --texts has no caption for it"
                return res
            tmpl.actions(c.content)
            tmpl.style(c.style)
        jm = bvhmod.load_joint_map(job.map_path)
        b = bvhmod.load_bvh(c.path)
        res.source_frames, res.source_fps = b.num_frames, b.fps
        mapped, rest = drop_rest_pose(jm.apply(b))
        joints = bvhmod.resample(mapped, b.fps, FPS)
        res.frames_20fps = len(joints)
        n_feat = len(joints) - 1
        if n_feat < job.min_frames:
            res.reason = f"too short: {n_feat} frames at {FPS} fps (< --min-frames {job.min_frames})"
            return res
        why, res.warnings = check_joints(joints)
        if rest:
            res.warnings.append("dropped the first frame: a T-pose before the take (a conversion's rest pose)")
        if why:
            res.reason = why
            return res
        def captions(mirrored: bool) -> list[str]:
            if job.texts:
                return [capmod.mirror_text(t, tmpl) for t in job.texts] if mirrored else list(job.texts)
            return capmod.make_captions(c.content, c.style, c.id, job.captions, mirrored=mirrored, templates=tmpl)

        out = Path(job.out)
        wins = windows(n_feat, job.max_frames)
        variants = [(False, joints, captions(False))]
        if job.mirror:
            variants.append((True, motion.mirror_joints(joints), captions(True)))
        for mirrored, jj, cc in variants:
            for w, (a, b_) in enumerate(wins):
                sid = ("M" if mirrored else "") + c.id + (f"_w{w}" if len(wins) > 1 else "")
                feats = motion.joints_to_hml(jj[a:b_])
                if not np.all(np.isfinite(feats)):
                    raise ValueError(f"non-finite features in {sid}")
                recon = motion.hml_to_joints(feats)
                np.save(out / "new_joint_vecs" / f"{sid}.npy", feats.astype(np.float32))
                np.save(out / "new_joints" / f"{sid}.npy", recon.astype(np.float32))
                (out / "texts" / f"{sid}.txt").write_text(
                    "".join(capmod.text_line(t, tmpl) + "\n" for t in cc), encoding="utf-8")
                res.samples.append({"id": sid, "frames": int(len(feats)), "mirrored": mirrored,
                                    "window": w if len(wins) > 1 else None})
        res.ok = True
        return res
    except (bvhmod.BvhError, capmod.CaptionError) as e:
        res.reason = str(e)
    except Exception as e:  # report everything, with its type
        res.reason = f"{type(e).__name__}: {e}"
    return res


# ---------------------------------------------------------------------------------------
# Summary


def summarize(results: list[Result], elapsed: float) -> dict:
    ok = [r for r in results if r.ok]
    skipped = [r for r in results if not r.ok]
    per_split = {}
    for s in SPLITS:
        samples = [x for r in ok if r.split == s for x in r.samples]
        frames = sum(x["frames"] for x in samples)
        per_split[s] = {
            "clips": sum(1 for r in ok if r.split == s),
            "samples": len(samples),
            "mirrored_samples": sum(1 for x in samples if x["mirrored"]),
            "frames": frames,
            "hours": round(frames / FPS / 3600, 4),
            "samples_under_40_frames": sum(1 for x in samples if x["frames"] < HML_MIN_FRAMES),
        }
    all_samples = [x for r in ok for x in r.samples]
    frames = sum(x["frames"] for x in all_samples)
    orig = [x for x in all_samples if not x["mirrored"]]
    return {
        "clips_found": len(results),
        "clips_imported": len(ok),
        "clips_skipped": len(skipped),
        "samples": len(all_samples),
        "frames": frames,
        "hours": round(frames / FPS / 3600, 4),
        "hours_unmirrored": round(sum(x["frames"] for x in orig) / FPS / 3600, 4),
        "windowed_clips": sum(1 for r in ok if any(x["window"] is not None for x in r.samples)),
        "samples_under_40_frames": sum(1 for x in all_samples if x["frames"] < HML_MIN_FRAMES),
        "max_sample_frames": max((x["frames"] for x in all_samples), default=0),
        "per_split": per_split,
        "per_content": dict(sorted(Counter(r.content for r in ok).items())),
        "per_style": dict(sorted(Counter(r.style for r in ok).items())),
        "skipped": {r.id: r.reason for r in skipped},
        "warnings": {r.id: r.warnings for r in ok if r.warnings},
        "seconds": round(elapsed, 1),
    }


def print_summary(s: dict, out: Path, file=None) -> None:
    p = lambda *a: print(*a, file=file or sys.stdout)  # noqa: E731
    p(f"imported {s['clips_imported']} of {s['clips_found']} clips into {out} "
      f"({s['samples']} samples, {s['frames']} frames at {FPS} fps, {s['hours']:.3f} h; "
      f"{s['hours_unmirrored']:.3f} h without mirrors; {s['windowed_clips']} clips cut into windows)")
    p(f"{'split':6s} {'clips':>6s} {'samples':>8s} {'frames':>9s} {'hours':>7s} {'<40 fr':>7s}")
    for k, v in s["per_split"].items():
        p(f"{k:6s} {v['clips']:6d} {v['samples']:8d} {v['frames']:9d} {v['hours']:7.3f} {v['samples_under_40_frames']:7d}")
    if s["samples_under_40_frames"]:
        p(f"note: {s['samples_under_40_frames']} samples are shorter than {HML_MIN_FRAMES} frames "
          f"(a HumanML3D-style loader with min length {HML_MIN_FRAMES} drops them)")
    if s["skipped"]:
        p(f"skipped {len(s['skipped'])} clips:")
        for k, v in s["skipped"].items():
            p(f"  {k}: {v}")
    if s["warnings"]:
        p(f"warnings on {len(s['warnings'])} clips (see import_summary.json)")


# ---------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="pmg-import-bvh",
        description="Import labelled BVH clips (<group>_<content>_<style>_<take>.bvh[.gz], or any name "
                    "captioned by --texts) into the HumanML3D layout: new_joints/, new_joint_vecs/, texts/, "
                    "split files, pmg_mean/std.")
    ap.add_argument("--src", required=True, type=Path, help="folder searched recursively for *.bvh and *.bvh.gz")
    ap.add_argument("--map", required=True, help="joint map: a bundled name (bandai_namco) or a .toml path")
    ap.add_argument("--out", required=True, type=Path, help="output dataset folder")
    ap.add_argument("--mirror", action="store_true", help="also write left/right mirrored copies M<id>")
    ap.add_argument("--limit", type=int, default=None, help="import only N clips, evenly spaced over the sorted ids")
    ap.add_argument("--include", action="append", default=None, metavar="GLOB",
                    help="import only clip ids matching this glob (repeatable)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--captions", type=int, default=3, help="template captions per clip (default 3)")
    ap.add_argument("--texts", type=Path, default=None, metavar="FILE",
                    help="captions of your own: lines '<clip id><TAB><caption>' (one per caption); "
                         "a clip named here may have any file name")
    ap.add_argument("--max-frames", type=int, default=DEFAULT_MAX_FRAMES,
                    help="cut longer clips into equal windows of at most this many frames (0: never; default 196)")
    ap.add_argument("--min-frames", type=int, default=2,
                    help="skip clips with fewer feature frames at 20 fps (default 2: keep all; "
                         "the loader applies its own minimum)")
    ap.add_argument("--val-frac", type=float, default=0.1)
    ap.add_argument("--test-frac", type=float, default=0.1)
    ap.add_argument("--overwrite", action="store_true",
                    help="delete an earlier import in --out (new_joints/, new_joint_vecs/, texts/, split files) first")
    ap.add_argument("--no-mean-std", action="store_true", help="do not compute pmg_mean.npy / pmg_std.npy")
    ap.add_argument("--stats-min-frames", type=int, default=HML_MIN_FRAMES,
                    help="min_frames of the samples pmg.data.compute_mean_std uses (the loader's minimum; default 40)")
    return ap


def _prepare_out(out: Path, overwrite: bool) -> None:
    subdirs = ("new_joints", "new_joint_vecs", "texts")
    existing = [d for d in subdirs if (out / d).exists() and any((out / d).iterdir())]
    if existing and not overwrite:
        raise SystemExit(f"pmg-import-bvh: {out} already holds an import ({', '.join(existing)}); "
                         f"pass --overwrite to replace it")
    for d in subdirs:
        if (out / d).exists():
            shutil.rmtree(out / d)
        (out / d).mkdir(parents=True)
    for f in ("train.txt", "val.txt", "test.txt", "all.txt", "train_val.txt", "import_summary.json",
              "pmg_mean.npy", "pmg_std.npy"):
        if (out / f).exists():
            (out / f).unlink()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.time()
    if not args.src.is_dir():
        print(f"pmg-import-bvh: --src {args.src} is not a folder", file=sys.stderr)
        return 2
    try:
        jm = bvhmod.load_joint_map(args.map)
    except bvhmod.BvhError as e:
        print(f"pmg-import-bvh: {e}", file=sys.stderr)
        return 2
    capmod.load_templates()
    all_clips = discover(args.src)
    if not all_clips:
        print(f"pmg-import-bvh: no .bvh or .bvh.gz files under {args.src}", file=sys.stderr)
        return 2
    texts: dict[str, list[str]] = {}
    if args.texts is not None:
        try:
            texts = read_texts(args.texts)
        except ValueError as e:
            print(f"pmg-import-bvh: {e}", file=sys.stderr)
            return 2
        unknown = sorted(set(texts) - {c.id for c in all_clips})
        if unknown:
            print(f"pmg-import-bvh: {args.texts} captions clips that are not under {args.src}: "
                  f"{', '.join(unknown[:5])}{' ...' if len(unknown) > 5 else ''}", file=sys.stderr)
            return 2
    split_of = assign_splits([c for c in all_clips if c.content or c.id in texts], args.val_frac, args.test_frac)
    clips = select_subset(all_clips, args.limit, args.include)
    if not clips:
        print("pmg-import-bvh: no clip matches --include", file=sys.stderr)
        return 2
    _prepare_out(args.out, args.overwrite)
    jobs = [_Job(clip=c, split=split_of.get(c.id, "train"), out=str(args.out), map_path=jm.path,
                 mirror=args.mirror, captions=args.captions, max_frames=args.max_frames,
                 min_frames=args.min_frames, texts=tuple(texts.get(c.id, ()))) for c in clips]
    print(f"pmg-import-bvh: {len(jobs)} clips from {args.src} with map {jm.name} ({jm.path}), "
          f"{args.workers} worker(s){', mirrored' if args.mirror else ''}", flush=True)
    results: list[Result] = []
    step = max(1, len(jobs) // 20)
    if args.workers <= 1:
        it = map(process_clip, jobs)
        pool = None
    else:
        pool = ProcessPoolExecutor(max_workers=args.workers)
        it = pool.map(process_clip, jobs, chunksize=8)
    try:
        for i, r in enumerate(it, 1):
            results.append(r)
            if not r.ok:
                print(f"  skip {r.id}: {r.reason}", flush=True)
            if i % step == 0 or i == len(jobs):
                print(f"  {i}/{len(jobs)} clips ({time.time() - t0:.0f} s)", flush=True)
    finally:
        if pool is not None:
            pool.shutdown()

    ok = [r for r in results if r.ok]
    ids = {s: [x["id"] for r in ok if r.split == s for x in r.samples] for s in SPLITS}
    for s in SPLITS:
        (args.out / f"{s}.txt").write_text("".join(i + "\n" for i in sorted(ids[s])), encoding="utf-8")
    (args.out / "train_val.txt").write_text("".join(i + "\n" for i in sorted(ids["train"] + ids["val"])),
                                            encoding="utf-8")
    (args.out / "all.txt").write_text("".join(i + "\n" for i in sorted(sum(ids.values(), []))), encoding="utf-8")

    summary = summarize(results, time.time() - t0)
    summary["mean_std"] = None
    if not args.no_mean_std:
        if not ids["train"]:
            print("pmg-import-bvh: warning: the train split is empty; pmg_mean/pmg_std not computed", file=sys.stderr)
        else:
            try:
                from .data import compute_mean_std
            except ImportError as e:
                print(f"pmg-import-bvh: warning: pmg.data.compute_mean_std unavailable ({e}); "
                      f"pmg_mean/pmg_std not computed", file=sys.stderr)
            else:
                try:
                    compute_mean_std(args.out, "train", min_frames=args.stats_min_frames)
                except Exception as e:  # noqa: BLE001 - report, keep the import
                    print(f"pmg-import-bvh: warning: compute_mean_std failed: {type(e).__name__}: {e}",
                          file=sys.stderr)
                else:
                    summary["mean_std"] = {"files": ["pmg_mean.npy", "pmg_std.npy"], "split": "train",
                                           "min_frames": args.stats_min_frames}
    summary["args"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    summary["joint_map"] = {"name": jm.name, "path": jm.path, "scale": jm.scale, "axes": list(jm.axes),
                            "sources": {n: s for n, s in zip(bvhmod.HML_JOINT_NAMES, jm.sources)}}
    summary["clips"] = [asdict(r) for r in results]
    (args.out / "import_summary.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    print_summary(summary, args.out)
    return 0 if ok else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
