"""The picture of docs/default-model.md, "Self-check": root paths and foot heights of three
unseen clips at 4 random given frames, the model as it is and with the self-check, beside
the real take and lerp (pmg.evaluate.write_figure).

    python models/scripts/hml_mirror_folder.py --mirrors /work/.mirror --out /tmp/hml_more
    python models/scripts/golden_clip_folder.py --out /tmp/hml_other
    python models/scripts/selfcheck_figure.py --more /tmp/hml_more --other /tmp/hml_other \
        --out docs/selfcheck-motion.png
"""

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pmg import evaluate as E  # noqa: E402
from pmg.sampler import generate_bundle  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default=str(Path(__file__).resolve().parents[1] / "bundles" / "default"))
    ap.add_argument("--more", required=True, help="the folder of hml_mirror_folder.py")
    ap.add_argument("--other", required=True, help="the folder of golden_clip_folder.py")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    m = E.load_model(bundle=a.bundle, threads=1)
    runs = []
    # (folder, clip index, pmg-eval seed): pmg-eval's placement and noise of that seed
    for data, ci, seed in ((a.more, 0, 1), (a.more, 1, 1), (a.other, 0, 3)):
        clips, _ = E.load_clips(data, "test", 64, 24, 196, seed)
        c = clips[ci]
        n = len(c.joints)
        fr = E.given_frames(n, 4, seed, ci)
        kfs = [(f, c.joints[f]) for f in fr]
        lerp = E.lerp_baseline(n, fr, c.joints[fr])
        other = [t for t in range(n) if t not in fr]
        lerr = 100 * E.joint_errors(lerp[other], c.joints[other]).mean()
        for check in (False, True):
            g = torch.Generator().manual_seed(E._derive(seed, ci, 4))
            r = generate_bundle(m.runner, c.caption, n, kfs, generator=g, self_check=check)
            err = 100 * E.joint_errors(r.joints[other], c.joints[other]).mean()
            label = f"PMG {'self-check, trust %.2f' % r.trust if check else 'as is'}: {err:.1f} cm (lerp {lerr:.1f})"
            print(c.id, label)
            runs.append({"id": c.id, "caption": c.caption, "frames": fr, "real": c.joints, "model": r.joints,
                         "lerp": lerp, "label": label})
    E.write_figure(a.out, runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
