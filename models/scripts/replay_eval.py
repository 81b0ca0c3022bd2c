"""pmg-eval on stored samples: a change to the output stages (pmg.decode, pmg.trust,
pmg.skeleton, pmg.footlock, pmg.floor) measured in seconds on the very samples the
network gave, instead of minutes of sampling with noise that hides a 0.1 cm change.

    python models/scripts/replay_eval.py record SAMPLES.pkl -- PMG-EVAL ARGS
    python models/scripts/replay_eval.py replay SAMPLES.pkl [--variant FILE.py] -- PMG-EVAL ARGS

``record`` runs pmg-eval and stores every ``pmg.sampler.sample_with`` result (the
normalized features of each generation) in call order. ``replay`` runs pmg-eval with the
same arguments and answers each call from the store, so only the output stages run: the
checked-out code, after ``FILE.py`` has run (a variant that patches a module, for example
``import pmg.trust as T; T.TRUST_NONE = 25.0``). Each call's text, length, given frames
and sampler settings must be the recorded one's (same bundle, data, seed, clip count and
K), else replay stops and says which call differs. The stage events' decoding, which no
figure reads, is skipped on replay.
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import pickle
import runpy
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import pmg.sampler as sampler  # noqa: E402
from pmg import evaluate  # noqa: E402
from pmg.motion import NUM_JOINTS  # noqa: E402

_SIGNATURE = inspect.signature(sampler.sample_with)


def _key(args: tuple, kwargs: dict) -> tuple:
    """What identifies one sample_with call: text, frames, given frames, K, steps, guidance."""
    a = _SIGNATURE.bind(*args, **kwargs)
    a.apply_defaults()
    a = a.arguments
    return (a["text"], int(a["n_frames"]), tuple(int(f) for f in np.asarray(a["given_frames"]).reshape(-1)),
            int(a["stages"]), int(a["steps"]), float(a["guidance"]))


def _recording(store: list):
    real = sampler.sample_with

    def sample_with(*args, **kwargs):
        res = real(*args, **kwargs)
        store.append((_key(args, kwargs), res))
        return res

    return sample_with


def _replaying(store: list):
    calls = iter(enumerate(store))

    def sample_with(*args, **kwargs):
        key = _key(args, kwargs)
        i, (want, res) = next(calls, (len(store), (None, None)))
        if want != key:
            raise SystemExit(f"replay_eval: call {i} is {key[:3]}..., the record has "
                             f"{'no more calls' if want is None else str(want[:3]) + '...'}: "
                             "replay with the record's pmg-eval arguments")
        return res

    return sample_with, calls


def _final_output_only(real):
    """pmg.sampler.output without the stage events' calls (known= given): no figure reads them."""

    def output(raw, given, transform, *, known=None, **kw):
        if known is not None:
            return SimpleNamespace(joints=np.zeros((len(raw), NUM_JOINTS, 3), np.float32))
        return real(raw, given, transform, **kw)

    return output


@contextlib.contextmanager
def replaying(path):
    """Inside, pmg.sampler answers every sample_with call from the store at ``path`` (in
    call order, each checked against the recorded call) and skips the stage events'
    output calls; leaving without an error, every recorded call must have been
    replayed. pmg.sampler is restored on leaving."""
    with open(path, "rb") as f:
        store = pickle.load(f)
    real_sample, real_output = sampler.sample_with, sampler.output
    sampler.sample_with, calls = _replaying(store)
    sampler.output = _final_output_only(real_output)
    try:
        yield
        left = sum(1 for _ in calls)
        if left:
            raise SystemExit(f"replay_eval: {left} recorded calls were not replayed: "
                             "replay with the record's pmg-eval arguments")
    finally:
        sampler.sample_with, sampler.output = real_sample, real_output


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        raise SystemExit("replay_eval: pmg-eval's arguments go after --")
    cut = argv.index("--")
    p = argparse.ArgumentParser(prog="replay_eval.py", description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=("record", "replay"))
    p.add_argument("samples", help="the store (pickle), written by record, read by replay")
    p.add_argument("--variant", help="a Python file run before replaying (patches the output stages)")
    a = p.parse_args(argv[:cut])
    if a.variant and a.mode == "record":
        raise SystemExit("replay_eval: --variant is for replay (record stores the network's samples)")
    if a.mode == "record":
        store: list = []
        real_sample = sampler.sample_with
        sampler.sample_with = _recording(store)
        try:
            rc = evaluate.main(argv[cut + 1:])
        finally:
            sampler.sample_with = real_sample
        with open(a.samples, "wb") as f:
            pickle.dump(store, f)
        return rc
    with replaying(a.samples):
        if a.variant:
            runpy.run_path(a.variant)
        return evaluate.main(argv[cut + 1:])


if __name__ == "__main__":
    sys.exit(main())
