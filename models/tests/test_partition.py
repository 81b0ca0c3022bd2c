import math
import random

import numpy as np
import pytest
import torch

from pmg.partition import distance_to_given, num_stages, stage_of_frames, stages_torch
from pmg.slots import build_cond, build_targets, cond_slots, gather_slots, scatter_slots


def brute_force(n, given, K):
    """The contract's rule written out loop by loop (Eq. 5 distance, the code's Eq. 6)."""
    if not given:
        return [1] * n
    d = [min(abs(i - g) for g in given) for i in range(n)]
    m = max(d)
    if m == 0:
        return [0] * n
    step = math.ceil(m / K)
    return [math.ceil(x / step) for x in d]


def paper_eq6(n, given, K):
    """The paper's Eq. 6 as printed: ceil(d(i) / max d * K)."""
    d = [min(abs(i - g) for g in given) for i in range(n)]
    m = max(d)
    return [math.ceil(x * K / m) for x in d]


def test_no_given_is_one_stage():
    assert stage_of_frames(7, [], 3).tolist() == [1] * 7
    assert num_stages(stage_of_frames(7, [], 3)) == 1


def test_all_given_is_nothing_to_generate():
    s = stage_of_frames(5, range(5), 3)
    assert s.tolist() == [0] * 5 and num_stages(s) == 0


def test_k_larger_than_max_distance_gives_fewer_stages():
    # max d = 2 with K = 3: step 1, stages 1-2 only
    assert stage_of_frames(5, [2], 3).tolist() == [2, 1, 0, 1, 2]
    # max d = 4, K = 3: step 2 -> stages 1, 1, 2, 2
    assert stage_of_frames(5, [0], 3).tolist() == [0, 1, 1, 2, 2]


def test_simple_examples():
    assert stage_of_frames(10, [0], 3).tolist() == [0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert stage_of_frames(10, [0], 1).tolist() == [0] + [1] * 9
    assert stage_of_frames(7, [0, 6], 3).tolist() == [0, 1, 2, 3, 2, 1, 0]
    assert stage_of_frames(1, [0], 3).tolist() == [0]
    assert stage_of_frames(0, [], 3).tolist() == []
    assert stage_of_frames(4, [1, 1], 2).tolist() == [1, 0, 1, 2]  # duplicates are fine


def test_errors():
    with pytest.raises(ValueError):
        stage_of_frames(5, [5], 3)
    with pytest.raises(ValueError):
        stage_of_frames(5, [-1], 3)
    with pytest.raises(ValueError):
        stage_of_frames(5, [1], 0)


def test_random_against_brute_force_and_paper():
    rng = random.Random(0)
    agree = 0
    for _ in range(400):
        n = rng.randint(1, 60)
        K = rng.randint(1, 6)
        given = rng.sample(range(n), rng.randint(0, min(n, 4)))
        s = stage_of_frames(n, given, K)
        assert s.dtype == np.int64
        assert s.tolist() == brute_force(n, given, K)
        if given:
            d = distance_to_given(n, given)
            assert d.tolist() == [min(abs(i - g) for g in given) for i in range(n)]
            assert ((s == 0) == (d == 0)).all()
        ns = num_stages(s)
        assert ns <= K
        assert set(range(1, ns + 1)) <= set(s.tolist())  # every stage 1..ns is non-empty
        if given and 0 < max(distance_to_given(n, given)) and max(distance_to_given(n, given)) % K == 0:
            # where K divides max d the code's rule and the paper's Eq. 6 coincide
            assert s.tolist() == paper_eq6(n, given, K)
            agree += 1
        if given:  # monotone in the distance
            d = distance_to_given(n, given)
            order = np.argsort(d, kind="stable")
            assert (np.diff(s[order]) >= 0).all()
    assert agree > 20


def test_torch_matches_numpy():
    rng = random.Random(1)
    B, T = 64, 40
    given = torch.zeros(B, T, dtype=torch.bool)
    lengths = torch.zeros(B, dtype=torch.int64)
    cases = []
    for b in range(B):
        n = rng.randint(1, T)
        if b == 0:
            g = list(range(n))  # all given
        elif b == 1:
            g = []
        else:
            g = rng.sample(range(n), rng.randint(0, min(n, 3)))
        lengths[b] = n
        given[b, g] = True
        if b % 5 == 0 and n < T:
            given[b, n:] = True  # flags past the length must be ignored
        cases.append((n, g))
    for K in (1, 3, 5):
        st = stages_torch(given, lengths, K)
        assert st.dtype == torch.int64
        for b, (n, g) in enumerate(cases):
            assert st[b, :n].tolist() == stage_of_frames(n, g, K).tolist()
            assert (st[b, n:] == -1).all()
    # per-row K
    Ks = torch.randint(1, 5, (B,))
    st = stages_torch(given, lengths, Ks)
    for b, (n, g) in enumerate(cases):
        assert st[b, :n].tolist() == stage_of_frames(n, g, int(Ks[b])).tolist()


# -- slots ------------------------------------------------------------------------------------


def test_gather_and_scatter():
    v = torch.arange(2 * 6 * 3, dtype=torch.float32).reshape(2, 6, 3) + 1
    m = torch.tensor([[0, 1, 0, 1, 1, 0], [1, 0, 0, 0, 0, 0]], dtype=torch.bool)
    s = gather_slots(v, m)
    assert s.values.shape == (2, 3, 3)
    assert s.pos.tolist() == [[1, 3, 4], [0, 0, 0]]
    assert s.valid.tolist() == [[True] * 3, [True, False, False]]
    assert torch.equal(s.values[0], v[0, [1, 3, 4]])
    assert (s.values[1, 1:] == 0).all()
    back = scatter_slots(torch.zeros_like(v), s.values * 2, s.pos, s.valid)
    assert torch.equal(back, torch.where(m[..., None], v * 2, 0))
    # an empty selection still has min_slots padding slots
    e = gather_slots(v, torch.zeros(2, 6, dtype=torch.bool), min_slots=1)
    assert e.values.shape == (2, 1, 3) and not e.valid.any() and (e.pos == 0).all()


def test_cond_kinds_and_no_frames_slot():
    T = 8
    frames = torch.randn(3, T, 5)
    stage = torch.tensor(
        [
            [0, 1, 2, 3, 3, 2, 1, 0],
            [1, 1, 1, 1, 1, 1, -1, -1],  # no given frame
            [2, 1, 0, 1, 2, -1, -1, -1],
        ]
    )
    c = build_cond(frames, stage, torch.tensor([3, 1, 1]))
    assert c.cond.shape == (3, 6, 5)
    assert c.cond_pos[0].tolist() == [0, 1, 2, 5, 6, 7]
    assert c.cond_kind[0].tolist() == [1, 2, 2, 2, 2, 1]
    assert c.cond_kind[1].tolist() == [3, 0, 0, 0, 0, 0]
    assert c.cond_pos[1].tolist() == [0] * 6 and (c.cond[1] == 0).all()
    assert c.cond_kind[2].tolist() == [1, 0, 0, 0, 0, 0] and c.cond_pos[2, 0] == 2
    assert torch.equal(c.cond[0, 3], frames[0, 5])
    t = build_targets(frames, stage, torch.tensor([3, 1, 1]))
    assert t.pos[0, :2].tolist() == [3, 4] and t.valid.sum(1).tolist() == [2, 6, 2]
    # a batch where no row has any obtained frame still gets width 1
    c = cond_slots(frames, torch.zeros(3, T, dtype=torch.bool), torch.zeros(3, T, dtype=torch.bool))
    assert c.cond.shape == (3, 1, 5) and c.cond_kind.tolist() == [[3], [3], [3]]
