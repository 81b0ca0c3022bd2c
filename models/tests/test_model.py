import torch

from pmg.diffusion import alphas_cumprod, eps_from_x0, q_sample, x0_loss
from pmg.model import ModelConfig, PMGModel, count_parameters

D = 267


def tiny(**kw):
    c = dict(text_dim=16, d_model=32, fsd_layers=2, tgb_layers=2, heads=2, ffn=64, max_position=64)
    c.update(kw)
    torch.manual_seed(0)
    return PMGModel(ModelConfig(**c)).eval()


def sample(G, C, L, kinds, seed):
    g = torch.Generator().manual_seed(seed)
    return dict(
        x=torch.randn(G, D, generator=g),
        x_pos=torch.randperm(40, generator=g)[:G].sort().values,
        t=torch.randint(0, 1000, (), generator=g),
        cond=torch.randn(C, D, generator=g) * torch.tensor([k != 3 for k in kinds])[:, None],
        cond_pos=torch.randperm(40, generator=g)[:C].sort().values,
        cond_kind=torch.tensor(kinds, dtype=torch.int64),
        text=torch.randn(L, 16, generator=g),
    )


def batch(samples):
    """Pad a list of samples into one batch (padding: values 0, pos 0, kind 0, invalid)."""
    B = len(samples)
    G = max(s["x"].shape[0] for s in samples)
    C = max(s["cond"].shape[0] for s in samples)
    L = max(s["text"].shape[0] for s in samples)
    out = dict(
        x=torch.zeros(B, G, D), x_pos=torch.zeros(B, G, dtype=torch.int64), x_valid=torch.zeros(B, G, dtype=torch.bool),
        t=torch.zeros(B, dtype=torch.int64),
        cond=torch.zeros(B, C, D), cond_pos=torch.zeros(B, C, dtype=torch.int64), cond_kind=torch.zeros(B, C, dtype=torch.int64),
        text=torch.zeros(B, L, 16), text_valid=torch.zeros(B, L, dtype=torch.bool),
    )
    for b, s in enumerate(samples):
        g, c, l = s["x"].shape[0], s["cond"].shape[0], s["text"].shape[0]
        out["x"][b, :g] = s["x"]
        out["x_pos"][b, :g] = s["x_pos"]
        out["x_valid"][b, :g] = True
        out["t"][b] = s["t"]
        out["cond"][b, :c] = s["cond"]
        out["cond_pos"][b, :c] = s["cond_pos"]
        out["cond_kind"][b, :c] = s["cond_kind"]
        out["text"][b, :l] = s["text"]
        out["text_valid"][b, :l] = True
    return out


def run(model, b):
    return model(b["x"], b["x_pos"], b["x_valid"], b["t"], b["cond"], b["cond_pos"], b["cond_kind"], b["text"], b["text_valid"])


def test_shapes_and_two_halves():
    m = tiny()
    b = batch([sample(5, 3, 4, [1, 2, 2], 0), sample(2, 1, 6, [3], 1)])
    with torch.no_grad():
        x0 = run(m, b)
        sem = m.semantics(b["text"], b["text_valid"], b["cond"], b["cond_pos"], b["cond_kind"])
        x0b = m.denoise(b["x"], b["x_pos"], b["x_valid"], b["t"], b["cond"], b["cond_pos"], b["cond_kind"], sem, b["text_valid"])
    assert x0.shape == (2, 5, D) and sem.shape == (2, 6, 32)
    assert torch.equal(x0, x0b)
    assert (x0[1, 2:] == 0).all()  # padded target slots come out as 0
    assert torch.isfinite(x0).all()


def test_padding_invariance():
    m = tiny()
    samples = [
        sample(3, 2, 5, [1, 2], 10),
        sample(7, 5, 2, [1, 1, 2, 2, 2], 11),
        sample(1, 1, 7, [3], 12),
        sample(4, 3, 3, [2, 1, 2], 13),
    ]
    with torch.no_grad():
        full = run(m, batch(samples))
        for i, s in enumerate(samples):
            alone = run(m, batch([s]))
            g = s["x"].shape[0]
            assert torch.allclose(full[i, :g], alone[0], atol=1e-5), (i, (full[i, :g] - alone[0]).abs().max())


def test_kind3_only_cond_and_no_target_rows_are_finite():
    m = tiny()
    s = sample(4, 1, 3, [3], 5)
    b = batch([s, sample(1, 2, 2, [1, 1], 6)])
    b["x_valid"][1] = False  # a row with no target at all
    with torch.no_grad():
        out = run(m, b)
    assert torch.isfinite(out).all()
    # kind 3 ignores the slot's values: the learned token is used instead
    b2 = {k: v.clone() for k, v in b.items()}
    b2["cond"][0, 0] = 123.0
    b2["cond_pos"][1, 1] = 0  # and a padding-invariance check on cond values of kind 0
    with torch.no_grad():
        assert torch.equal(run(m, b2)[0], out[0])


def test_timestep_and_cond_matter_and_eval_is_deterministic():
    m = tiny(dropout=0.5)
    b = batch([sample(4, 2, 3, [1, 2], 7)])
    with torch.no_grad():
        a = run(m, b)
        assert torch.equal(a, run(m, b))  # dropout off in eval
        b2 = dict(b, t=b["t"] + 100)
        assert not torch.allclose(a, run(m, b2))
        b3 = dict(b, cond_kind=torch.tensor([[1, 1]]))
        assert not torch.allclose(a, run(m, b3))
    m.train()
    with torch.no_grad():
        assert not torch.equal(run(m, b), run(m, b))


def test_gradients_reach_every_parameter():
    m = tiny(dropout=0.0).train()
    b = batch([sample(4, 2, 3, [1, 2], 8), sample(2, 1, 2, [3], 9)])
    run(m, b).pow(2).sum().backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
    assert all(p.grad.abs().sum() > 0 for n, p in m.named_parameters()), "some parameter got a zero gradient"


def test_paper_size_parameter_count():
    torch.manual_seed(0)
    n384 = count_parameters(PMGModel(ModelConfig(text_dim=384)))
    n512 = count_parameters(PMGModel(ModelConfig(text_dim=512)))
    assert n512 - n384 == 128 * 512
    assert abs(n512 - 39.31e6) < 0.01e6  # the code notes' estimate for the official (CLIP 512) model


def test_diffusion_helpers():
    ac = alphas_cumprod()
    assert ac.dtype == torch.float64 and ac.shape == (1000,)
    assert abs(float(ac[0]) - (1 - 1e-4)) < 1e-12 and float(ac[-1]) < 1e-4
    x0 = torch.randn(3, 4, D)
    n = torch.randn(3, 4, D)
    t = torch.tensor([0, 500, 999])
    xt = q_sample(x0, t, n)
    assert torch.allclose(eps_from_x0(xt, x0, t), n, atol=1e-3)
    valid = torch.tensor([[1, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]], dtype=torch.bool)
    loss = x0_loss(x0 + 1.0, x0, valid)
    assert torch.allclose(loss, torch.tensor(1.0))
    assert float(x0_loss(x0, x0 + 1, torch.zeros_like(valid))) == 0.0
